"""The sampled control law: its equations, its discretisation and its safety (docs/derivations.md,
docs/safety.md)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ibnlf_ros.core import iblf, saturation
from ibnlf_ros.core.controller import IblfController
from ibnlf_ros.core.errors import (
    ImplausibleInputError,
    NonFiniteInputError,
    ParameterError,
    ReferenceError_,
    ShapeError,
)
from ibnlf_ros.core.kinematics import RRPKinematics
from ibnlf_ros.core.rbf import RBFNetwork
from ibnlf_ros.params.controller import controller_params_from

KIN = RRPKinematics()
Q0 = KIN.ik(np.array([0.21, 0.64, 0.84]))
DQ0 = np.array([0.1, -0.2, 0.05])
XD = np.array([0.2, 0.6, 0.8])
DXD = np.array([0.0, 0.3, -0.2])
DDXD = np.array([0.0, -0.5, 0.1])


def make(**over):
    values = {'effort_limit': [1000.0] * 3}
    values.update(over)
    return IblfController(controller_params_from(values))


def test_command_is_equation_19_20_written_out():
    c = make(weight_initial=0.01)
    p = c.params
    tau, d = c.step(Q0, DQ0, XD, DXD, DDXD, 0.0)
    x, J = KIN.fk(Q0), KIN.jacobian(Q0)
    dx = J @ DQ0
    alpha, dalpha = iblf.virtual_control_rate(x, dx, XD, DXD, DDXD, p.kc, p.kz)
    omega = dx - alpha
    S = RBFNetwork(p.nn)(np.concatenate([x, dx, alpha, dalpha]))
    tau_x = (-p.kw * omega - iblf.barrier_term(x, XD, p.kc) + 0.01 * S.sum()
             - p.p_hat_initial * np.tanh(omega / p.delta))
    assert np.allclose(d.tau_x[0], tau_x, rtol=1e-12)
    assert np.allclose(tau, J.T @ tau_x, rtol=1e-12)
    assert np.allclose(d.z[0], x - XD) and np.allclose(d.omega[0], omega)


def test_adaptation_is_forward_euler_with_the_measured_interval():
    c = make()
    p = c.params
    _, d0 = c.step(Q0, DQ0, XD, DXD, DDXD, 0.0)
    S0 = RBFNetwork(p.nn)(np.concatenate([d0.x[0], d0.dx[0], d0.alpha[0], d0.dalpha[0]]))
    w0 = np.zeros((3, p.nn.nodes))
    dW = -p.gamma[:, None] * (np.outer(d0.omega[0], S0) + p.sigma[:, None] * w0)   # (22)
    dp = d0.omega[0] * np.tanh(d0.omega[0] / p.delta) - p.sigma_p * p.p_hat_initial  # (23)
    c.step(Q0, DQ0, XD, DXD, DDXD, 0.002)
    assert np.allclose(c.state.W[0], 0.002 * dW, rtol=1e-12, atol=1e-300)
    assert np.allclose(c.state.p_hat[0], p.p_hat_initial + 0.002 * dp, rtol=1e-12)


@pytest.mark.parametrize('dt', [0.0, -0.001])
def test_no_adaptation_step_when_stamps_do_not_increase(dt):
    c = make()
    c.step(Q0, DQ0, XD, DXD, DDXD, 0.0)
    W, p = c.state.W.copy(), c.state.p_hat.copy()
    tau, d = c.step(Q0, DQ0, XD, DXD, DDXD, dt)
    assert np.array_equal(c.state.W, W) and np.array_equal(c.state.p_hat, p)
    assert np.all(np.isfinite(tau)) and d.adapted_dt[0] == 0.0


def test_a_long_gap_is_capped_in_the_adaptation_step():
    c = make(max_adaptation_dt=0.01)
    c.step(Q0, DQ0, XD, DXD, DDXD, 0.0)
    _, d = c.step(Q0, DQ0, XD, DXD, DDXD, 5.0)
    assert d.dt_capped and d.adapted_dt[0] == 0.01


@pytest.mark.parametrize('field', ['q', 'dq', 'x_ref', 'dx_ref', 'ddx_ref'])
@pytest.mark.parametrize('bad', [np.nan, np.inf, -np.inf])
def test_non_finite_input_raises_a_domain_error_naming_it(field, bad):
    args = dict(q=Q0.copy(), dq=DQ0.copy(), x_ref=XD.copy(), dx_ref=DXD.copy(),
                ddx_ref=DDXD.copy())
    args[field][1] = bad
    with pytest.raises(NonFiniteInputError, match=f'^{field} must be finite'):
        make().step(args['q'], args['dq'], args['x_ref'], args['dx_ref'], args['ddx_ref'], 0.001)


def test_wrong_shapes_and_bad_dt_are_refused():
    with pytest.raises(ShapeError, match=r'shape \(3,\)'):
        make().step(Q0[:2], DQ0, XD, DXD, DDXD, 0.001)
    with pytest.raises(NonFiniteInputError, match='dt must be finite, got nan'):
        make().step(Q0, DQ0, XD, DXD, DDXD, float('nan'))


def test_a_reference_outside_the_box_is_refused():
    with pytest.raises(ReferenceError_, match='leaves the constraint set'):
        make().step(Q0, DQ0, np.array([0.3, 0.6, 0.8]), DXD, DDXD, 0.001)


@pytest.mark.parametrize('x_out', [[0.25, 0.64, 0.84], [0.3, 0.64, 0.84], [-0.26, 0.7, 0.9],
                                   [0.1, 1.4, 0.2], [0.1, 0.3, -1.5]])
def test_outside_the_barrier_a_bounded_push_back_at_the_effort_limit(x_out):
    c = make(effort_limit=[50.0, 40.0, 30.0])
    q = KIN.ik(np.array(x_out))
    tau, d = c.step(q, DQ0, XD, DXD, DDXD, 0.001)
    assert d.violation[0] and np.all(np.isfinite(tau))
    lim = np.array([50.0, 40.0, 30.0])
    assert np.max(np.abs(tau) / lim) == pytest.approx(1.0)
    # the push points back inside on the violated axes: task-space power along x is negative
    x = KIN.fk(q)
    J = KIN.jacobian(q)
    violated = np.abs(x) >= c.params.kc
    f_task = np.linalg.solve(J.T, tau)            # the task force that tau realises
    assert np.all(np.sign(f_task[violated]) == -np.sign(x[violated]))
    assert np.all(c.state.pending_dW() == 0.0)    # no adaptation outside the barrier


def test_saturation_clips_and_stops_the_adaptation_winding_up():
    c = make(effort_limit=[1.0, 1.0, 1.0])
    tau, d = c.step(Q0, DQ0, XD, DXD, DDXD, 0.0)
    assert d.saturated[0] and np.all(np.abs(tau) <= 1.0)
    assert np.max(np.abs(d.tau_unsaturated)) > 1.0
    W = c.state.W.copy()
    c.step(Q0, DQ0, XD, DXD, DDXD, 0.001)
    assert np.array_equal(c.state.W, W)


def test_freeze_and_reset():
    c = make()
    c.step(Q0, DQ0, XD, DXD, DDXD, 0.0)
    c.step(Q0, DQ0, XD, DXD, DDXD, 0.001)
    c.frozen = True
    W = c.state.W.copy()
    c.step(Q0, DQ0, XD, DXD, DDXD, 0.001)
    assert np.array_equal(c.state.W, W) and np.any(W != 0)
    c.reset_adaptation()
    assert np.all(c.state.W == 0.0) and np.allclose(c.state.p_hat, 0.1)


@pytest.mark.parametrize('over,msg', [
    ({'kz': [5.0, -1.0, 5.0]}, r'kz: expected every value > 0'),
    ({'kw': [1.0, 2.0]}, 'kw: expected length 3, got length 2'),
    ({'gamma': [1.0, float('nan'), 1.0]}, 'gamma: expected finite numbers'),
    ({'nn.centers': 'ring'}, "nn.centers: expected one of"),
    ({'bogus': 1.0}, 'bogus: unknown parameter'),
    ({'adaptation_freeze': 'brake'},
     r"adaptation_freeze: expected one of \['limits', 'brakes'\], got 'brake'"),
    ({'adaptation_max_error': -0.1}, r'adaptation_max_error: expected every value >= 0, got -0.1'),
    ({'adaptation_max_error': float('nan')}, 'adaptation_max_error: expected finite numbers'),
])
def test_bad_parameters_name_the_field_value_and_expectation(over, msg):
    with pytest.raises(ValueError, match=msg):
        controller_params_from(over)


def test_parameter_dataclass_validates_directly():
    p = controller_params_from({})
    with pytest.raises(ParameterError, match=r'delta must be > 0 on every axis, got \[0.1, 0.0'):
        type(p)(**{**p.__dict__, 'delta': [0.1, 0.0, 0.1]})
    with pytest.raises(ParameterError, match=r"adaptation_freeze must be one of 'limits', "
                                             r"'brakes', got 'always'"):
        type(p)(**{**p.__dict__, 'adaptation_freeze': 'always'})
    with pytest.raises(ParameterError, match=r'adaptation_max_error must be a finite number '
                                             r'>= 0 \[m\], got -1.0'):
        type(p)(**{**p.__dict__, 'adaptation_max_error': -1.0})


def test_batched_step_equals_separate_steps():
    qs = np.stack([Q0, KIN.ik(np.array([0.1, -0.5, 0.9]))])
    dqs = np.stack([DQ0, -DQ0])
    cb = IblfController(controller_params_from({}), batch=2)
    taub, _ = cb.step(qs, dqs, XD, DXD, DDXD, 0.0)
    for i in range(2):
        tau, _ = make(effort_limit=[100.0] * 3).step(qs[i], dqs[i], XD, DXD, DDXD, 0.0)
        assert np.allclose(taub[i], tau, rtol=1e-13)


DIAG = ('x', 'dx', 'z', 'omega', 'alpha', 'dalpha', 'tau_x', 'tau_unsaturated',
        'weight_norms', 'p_hat', 'barrier_margin', 'saturated', 'violation', 'shortfall')


@pytest.mark.parametrize('over', [
    {},                                                     # the default RBF, limits of 1000
    {'effort_limit': [15.0] * 3},                           # the allocation and brakes act
    {'box_center': [-0.02, -0.05, 0.1], 'effort_limit': [40.0] * 3},       # a centred box
    {'nn.basis': 'structured', 'nn.lattice': [2, 4, 4], 'nn.factor_limit': 2.0,
     'effort_limit': [25.0] * 3},
    # frozen while a brake acts (the wall at x1 = 0.24) with limits that rarely bind
    {'effort_limit': [300.0] * 3, 'adaptation_freeze': 'brakes'},
    {'nn.basis': 'structured', 'nn.lattice': [2, 4, 4], 'nn.factor_limit': 2.0,
     'effort_limit': [300.0] * 3, 'adaptation_freeze': 'brakes'}])
def test_one_robot_path_equals_the_batched_path_over_many_steps(over):
    """The one-robot step (floats, the quick test of ``saturation``) against the batched
    arrays: effort, every diagnostic, W and p_hat, sample by sample, while the weights adapt,
    the limits bind, the brakes act and (with the centred box) the arm leaves the box."""
    p = controller_params_from(dict({'gamma': [500.0] * 3, 'sigma': [0.01] * 3}, **over))
    rng = np.random.default_rng(9)
    q0 = np.stack([KIN.ik(np.array(x)) for x in ([0.2, 0.6, 0.8], [-0.1, 0.9, -0.4],
                                                  [0.24, -0.7, 0.6])])
    one = [IblfController(p) for _ in range(3)]
    many = IblfController(p, batch=3)
    acted = {'saturated': False, 'violation': False}
    braked = 0                    # samples frozen with no limit bound and inside the box
    for k in range(60):
        q = q0 + 0.02 * np.sin(0.2 * k + np.arange(3))[:, None]
        dq = rng.normal(0.0, 0.5, (3, 3))
        xd = np.array([0.15, 0.6 + 0.01 * k, 0.75])
        ref = (xd, [0.0, 0.5, -0.2], [0.0, 1.0, 0.0], 0.001 if k else 0.0)
        tb, db = many.step(q, dq, *ref)
        for i, c in enumerate(one):
            t1, d1 = c.step(q[i], dq[i], *ref)
            np.testing.assert_allclose(t1, tb[i], rtol=1e-12, atol=1e-12)
            for f in DIAG:
                np.testing.assert_allclose(getattr(d1, f)[0], getattr(db, f)[i], rtol=1e-12,
                                           atol=1e-12, err_msg=f)
            assert c.state.active[0] == many.state.active[i], (k, i)   # the same freeze
        for f in acted:
            acted[f] |= bool(np.any(getattr(db, f)))
        braked += int(np.sum(~many.state.active & ~db.saturated & ~db.violation))
    for i, c in enumerate(one):
        np.testing.assert_allclose(c.state.W[0], many.state.W[i], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(c.state.p_hat[0], many.state.p_hat[i], rtol=1e-12)
    assert np.abs(many.state.W).max() > 0.0
    if 'effort_limit' in over:
        assert acted['saturated']
    if 'box_center' in over:
        assert acted['violation']
    # only adaptation_freeze 'brakes' freezes where no limit binds (a brake acts there)
    assert (braked > 0) == (over.get('adaptation_freeze') == 'brakes'), braked


def _approaching_a_face():
    """(q, dq): 5 cm from the face x1 = +kc1, approaching it at 2.5 m/s, where the box brake
    of limits 1000 allows sqrt(2 a h) = 1.9 m/s (a = 0.2 * 1000 / 5.5): the brake acts."""
    q = KIN.ik(np.array([0.2, 0.6, 0.8]))
    return q, np.linalg.solve(KIN.jacobian(q), [2.5, 0.0, 0.0])


@pytest.mark.parametrize('batch', [1, 2])
def test_adaptation_freeze_brakes_stops_the_adaptation_while_a_brake_acts(batch):
    """adaptation_freeze: with 'brakes' no step of (22)-(23) follows a sample where a brake
    acts and no limit binds; with 'limits' (the default, the paper's law there) one does. The
    brake is checked with saturation.brake_force, not the controller's own flags."""
    q, dq = _approaching_a_face()
    if batch == 2:
        q, dq = np.stack([q, q]), np.stack([dq, dq])
    ref = (np.array([0.2, 0.6, 0.8]), np.zeros(3), np.zeros(3))
    after = {}
    for mode in ('limits', 'brakes'):
        p = controller_params_from({'effort_limit': [1000.0] * 3, 'gamma': [500.0] * 3,
                                    'sigma': [0.01] * 3, 'adaptation_freeze': mode})
        c = IblfController(p, batch=batch)
        _, d = c.step(q, dq, *ref, 0.0)
        brake = saturation.brake_force(d.x, d.dx, p.kc, *saturation.brake_parameters(
            p.effort_limit, p.safety_mass, p.kc))
        assert np.all(brake[:, 0] < 0.0) and np.all(brake[:, 1:] == 0.0)  # acts, inwards
        assert not d.saturated.any() and not d.violation.any()          # no limit binds
        p_hat = c.state.p_hat.copy()
        c.step(q, dq, *ref, 0.001)
        after[mode] = (c.state.W.copy(), c.state.p_hat.copy(), p_hat)
    W, p_hat, p_hat0 = after['brakes']
    assert np.all(W == 0.0) and np.array_equal(p_hat, p_hat0)     # nothing adapted
    W, p_hat, p_hat0 = after['limits']
    assert np.abs(W).max() > 1e-6 and not np.array_equal(p_hat, p_hat0)   # adapted


@pytest.mark.parametrize('batch', [1, 2])
def test_adaptation_max_error_stops_the_adaptation_while_the_error_is_large(batch):
    """adaptation_max_error e: no step of (22)-(23) follows a sample where ||z|| >= e, one
    follows where ||z|| < e; 0 (the default) adapts at any error. No limit binds and no brake
    acts here, so nothing else freezes it."""
    x0 = np.array([0.1, 0.6, 0.7])
    q = KIN.ik(x0)
    if batch == 2:
        q = np.stack([q, q])
    dq = np.zeros_like(q)
    got = {}
    for e, off in ((0.0, 0.3), (0.1, 0.3), (0.1, 0.05)):
        xd = x0 + np.array([0.0, off, 0.0])                      # ||z|| = off
        p = controller_params_from({'gamma': [500.0] * 3, 'sigma': [0.01] * 3,
                                    'adaptation_max_error': e})
        c = IblfController(p, batch=batch)
        _, d = c.step(q, dq, xd, np.zeros(3), np.zeros(3), 0.0)
        assert np.allclose(np.linalg.norm(d.z, axis=-1), off)
        assert not d.saturated.any() and not d.violation.any()
        p_hat = c.state.p_hat.copy()
        c.step(q, dq, xd, np.zeros(3), np.zeros(3), 0.001)
        got[e, off] = (np.abs(c.state.W).max(), not np.array_equal(c.state.p_hat, p_hat))
    assert got[0.0, 0.3][0] > 1e-6 and got[0.0, 0.3][1]          # off: adapts at 0.3 m
    assert got[0.1, 0.3] == (0.0, False)                          # 0.3 >= 0.1: frozen
    assert got[0.1, 0.05][0] > 1e-6 and got[0.1, 0.05][1]        # 0.05 < 0.1: adapts


def test_adaptation_freeze_brakes_is_the_default_law_where_no_brake_acts():
    """Away from the walls, the keep-out cylinder and the spin limit, 'brakes' and 'limits'
    give the same efforts, weights and p_hat to the last bit."""
    runs = {}
    for mode in ('limits', 'brakes'):
        c = make(gamma=[500.0] * 3, sigma=[0.01] * 3, adaptation_freeze=mode)
        taus = [c.step(Q0 + 0.001 * k, DQ0, XD, DXD, DDXD, 0.001 if k else 0.0)[0]
                for k in range(30)]
        runs[mode] = (np.array(taus), c.state.W.copy(), c.state.p_hat.copy())
    for a, b in zip(runs['limits'], runs['brakes']):
        assert np.array_equal(a, b)
    assert np.abs(runs['brakes'][1]).max() > 0.0


finite = st.floats(-1e3, 1e3, allow_nan=False)
anyfloat = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-10, 10))


@settings(max_examples=300, deadline=None)
@given(q=st.lists(anyfloat, min_size=3, max_size=3), dq=st.lists(anyfloat, min_size=3, max_size=3),
       xr=st.lists(st.floats(-2, 2), min_size=3, max_size=3), dt=anyfloat)
def test_property_finite_bounded_command_or_a_named_domain_error(q, dq, xr, dt):
    c = make(effort_limit=[20.0, 20.0, 20.0])
    try:
        tau, d = c.step(np.array(q), np.array(dq), np.array(xr), DXD, DDXD, dt)
    except (NonFiniteInputError, ReferenceError_, ImplausibleInputError) as exc:
        assert str(exc).split(' ')[0] in ('q', 'dq', 'x_ref', 'dt'), str(exc)
        return
    assert np.all(np.isfinite(tau)) and np.all(np.abs(tau) <= 20.0)
