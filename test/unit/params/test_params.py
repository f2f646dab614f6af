"""Parameter schemas without ROS: integers accepted as doubles, repeated or empty joint names
refused, bounds that keep the law finite, and reasons that name the field and the value."""

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from ibnlf_ros.core.controller import IblfController
from ibnlf_ros.core.errors import ParameterError
from ibnlf_ros.core.kinematics import RRPKinematics
from ibnlf_ros.core.rbf import LAYOUTS
from ibnlf_ros.params.controller import CONTROLLER_SCHEMA, controller_params_from
from ibnlf_ros.params.plant import PLANT_SCHEMA
from ibnlf_ros.params.spec import ParamSpec, merge, to_markdown, validate
from sim_plant.config import PlantConfig

SPECS = {s.name: s for s in CONTROLLER_SCHEMA}


def test_integers_are_accepted_and_become_floats_where_doubles_are_expected():
    v = merge(CONTROLLER_SCHEMA, {'kz': [4, 4, 4], 'state_timeout': 1, 'nn.width': 25},
              'ibnlf_controller')
    assert v['kz'] == [4.0, 4.0, 4.0] and all(type(k) is float for k in v['kz'])
    assert type(v['state_timeout']) is float and type(v['nn.width']) is float
    assert type(v['nn.nodes']) is int                      # integers stay integers
    p = controller_params_from({'kz': [4, 4, 4], 'kc': [1, 2, 2]})
    assert p.kz.dtype == float and p.kc.tolist() == [1.0, 2.0, 2.0]


@pytest.mark.parametrize('value,msg', [
    ([4, True, 4], r'kz: expected a number, got True'),
    (['4', 4, 4], r"kz: expected a number, got '4'"),
    ([4, 4, 10 ** 400], r'kz: expected finite numbers'),
    ([4, 4], r'kz: expected length 3, got length 2: \[4, 4\]'),
])
def test_what_is_not_a_number_is_still_refused(value, msg):
    assert len(validate(CONTROLLER_SCHEMA, {'kz': value})) == 1
    with pytest.raises(ValueError, match=msg):
        controller_params_from({'kz': value})


@pytest.mark.parametrize('schema', [CONTROLLER_SCHEMA, PLANT_SCHEMA], ids=['controller', 'plant'])
@pytest.mark.parametrize('joints,msg', [
    (['joint1', 'joint1', 'joint3'], r"joints: expected distinct values, got \['joint1', "
                                     r"'joint1', 'joint3'\] \(\['joint1'\] repeated\)"),
    (['a', 'b', 'a'], r"\(\['a'\] repeated\)"),
    (['joint1', '', 'joint3'], r"joints: expected non-empty names, got \['joint1', '', "
                               r"'joint3'\]"),
])
def test_repeated_or_empty_joint_names_are_refused(schema, joints, msg):
    with pytest.raises(ValueError, match=msg):
        merge(schema, {'joints': joints}, 'node')


def test_plant_config_refuses_repeated_joint_names():
    with pytest.raises(ValueError, match=r'joints: expected distinct values'):
        PlantConfig({'joints': ['q', 'q', 'r']})
    assert PlantConfig({'joints': ['a', 'b', 'c'], 'dt': 1}).dt == 1.0


@pytest.mark.parametrize('over,msg', [
    ({'kc': [0.25, 1.3, 1e200]}, r'kc: expected every value <= 100, got \[0.25, 1.3, 1e\+200\]'),
    ({'kc': [1e-300, 1.3, 1.3]}, r'kc: expected every value >= 0.001'),
    ({'kz': [1e10, 5.0, 5.0]}, r'kz: expected every value <= 1e\+09'),
    ({'kw': [1e300, 5.0, 5.0]}, r'kw: expected every value <= 1e\+09'),
    ({'gamma': [1e12, 5.0, 5.0]}, r'gamma: expected every value <= 1e\+09'),
    ({'effort_limit': [1e300, 5.0, 5.0]}, r'effort_limit: expected every value <= 1e\+09'),
    ({'weight_initial': -1e300}, r'weight_initial: expected every value >= -1e\+06'),
    ({'nn.width': 1e-300}, r'nn.width: expected every value >= 1e-09'),
    ({'nn.input_scale': [1e300] + [1.0] * 11}, r'nn.input_scale: expected every value <= 1e\+06'),
    ({'nn.range_high': [1e300] * 12}, r'nn.range_high: expected every value <= 1e\+06'),
    ({'nn.nodes': 10 ** 9}, r'nn.nodes: expected every value <= 100000'),
    ({'max_adaptation_dt': 1e3}, r'max_adaptation_dt: expected every value <= 1'),
])
def test_finite_values_that_would_overflow_the_law_are_refused(over, msg):
    with pytest.raises(ValueError, match=msg):
        controller_params_from(over)


def test_an_unstable_euler_step_of_the_weight_leakage_is_refused():
    with pytest.raises(ParameterError, match=r'gamma \* sigma \* max_adaptation_dt must be < 2 '
                                             r'on every axis .*got \[1.0, 1.0, 2.0\]'):
        controller_params_from({'gamma': [100.0, 100.0, 200.0], 'sigma': [1.0] * 3,
                                'max_adaptation_dt': 0.01})
    controller_params_from({'gamma': [199.0] * 3, 'sigma': [1.0] * 3})   # 1.99: stable


def test_markdown_states_every_bound():
    row = [r for r in to_markdown(CONTROLLER_SCHEMA).splitlines() if r.startswith('| `kc`')][0]
    assert 'Values >= 0.001 and <= 100.' in row
    row = [r for r in to_markdown(CONTROLLER_SCHEMA).splitlines()
           if r.startswith('| `joints`')][0]
    assert 'Distinct, non-empty names.' in row


def test_input_scale_is_documented_as_a_multiplier():
    text = SPECS['nn.input_scale'].description
    assert 'divisor' not in text and 'multiplying' in text and '0 ignores an input' in text


def test_schema_spec_refuses_a_bad_default_with_the_reason():
    with pytest.raises(ValueError, match=r'default of j: expected distinct values'):
        ParamSpec('j', 'string_array', ['a', 'a'], 'names', distinct=True)


# -- any parameter set the schema accepts gives finite commands on in-box states ------------

def _log_uniform(low, high):
    return st.floats(math.log10(low), math.log10(high)).map(lambda e: 10.0 ** e)


def _gains(name):
    s = SPECS[name]
    low = s.min if s.min else 1e-9
    return st.lists(st.one_of(_log_uniform(low, s.max), st.sampled_from([low, s.max])),
                    min_size=3, max_size=3)


# fractions of the half-width, down to the last doubles before the barrier
_edge = st.one_of(st.floats(-0.999, 0.999), st.sampled_from([1 - 1e-15, -(1 - 1e-15), 0.0]),
                  st.integers(1, 15).map(lambda k: 1.0 - 10.0 ** -k))
_speed = st.one_of(st.just(0.0), _log_uniform(1e-6, 1e5).flatmap(
    lambda m: st.sampled_from([m, -m])))


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.filter_too_much,
                                                                  HealthCheck.too_slow])
@given(kz=_gains('kz'), kw=_gains('kw'), gamma=_gains('gamma'), delta=_gains('delta'),
       limit=_gains('effort_limit'), p0=_gains('p_hat_initial'),
       euler=st.floats(0.0, 1.99), h=_log_uniform(1e-6, 1.0),
       w0=st.sampled_from([-1e6, 0.0, 0.01, 1e6]),
       width=st.sampled_from([1e-9, 0.06, 25.0, 1e12]),
       scale=st.sampled_from([0.0, 1.0, 1e6]), layout=st.sampled_from(LAYOUTS),
       span=st.sampled_from([1.0, 1e6]),
       q=st.tuples(st.floats(-math.pi, math.pi), st.floats(-math.pi, math.pi),
                   st.floats(-50.0, 50.0)),
       dq=st.tuples(_speed, _speed, _speed), u=st.tuples(_edge, _edge, _edge),
       ud=st.tuples(_edge, _edge, _edge), dxd=st.tuples(_speed, _speed, _speed),
       ddxd=st.tuples(_speed, _speed, _speed), slack=st.floats(0.0, 1.0))
def test_any_accepted_parameter_set_gives_finite_bounded_commands_inside_the_box(
        kz, kw, gamma, delta, limit, p0, euler, h, w0, width, scale, layout, span, q, dq, u,
        ud, dxd, ddxd, slack):
    x = RRPKinematics().fk(np.array(q))
    # the box holds x strictly (|x_i| = |u_i| kc_i, |u_i| < 1) whenever kc fits in the schema
    frac = np.maximum(np.abs(u), 1e-12)
    kc = np.maximum(np.abs(x) / frac, 1e-3)
    assume(np.all(kc <= 100.0) and np.all(np.abs(x) < kc))
    sigma = [min(euler / (g * h), 1e6) for g in gamma]
    values = {'kc': kc.tolist(), 'kz': kz, 'kw': kw, 'gamma': gamma, 'sigma': sigma,
              'delta': delta, 'effort_limit': limit, 'p_hat_initial': p0,
              'sigma_p': [slack * 1e6] * 3, 'weight_initial': w0, 'max_adaptation_dt': h,
              'nn.nodes': 16, 'nn.centers': layout, 'nn.width': width,
              'nn.input_scale': [scale] * 12, 'nn.range_low': [-span] * 12,
              'nn.range_high': [span] * 12, 'nn.grid_inputs': [0]}
    assert validate(CONTROLLER_SCHEMA, values) == []
    try:
        params = controller_params_from(values)
    except ParameterError:
        assume(False)                   # refused by the law's own checks: nothing to run
    c = IblfController(params)
    xd = np.array(ud) * kc
    for dt in (0.0, h, h):
        tau, diag = c.step(np.array(q), np.array(dq), xd, np.array(dxd), np.array(ddxd), dt)
        assert np.all(np.isfinite(tau)) and np.all(np.abs(tau) <= params.effort_limit)
        assert np.all(np.isfinite(c.state.W)) and np.all(np.isfinite(c.state.p_hat))
