"""The compiled plant's arm (sim_plant/plant_rt.c, ``ibnlf_plant_steps``: the C thread's own
step, without rcl) against ``SimulatedArm.advance``, sample by sample, to 1e-9: effort
clipping, a disturbance from disturbance_start, a payload step, several substep counts and
the divergence check; and its reading of the command labels against
``conversions.command_stamp`` / ``command_is_fault``."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ibnlf_ros.nodes.conversions import command_is_fault, command_msg, command_stamp
from sim_plant.arm import SimulatedArm
from sim_plant.config import PlantConfig
from sim_plant.dynamics import PlantDivergedError

compiled = pytest.importorskip('sim_plant.compiled')


@pytest.fixture(scope='module', autouse=True)
def lib():
    try:
        return compiled.library()
    except compiled.PlantUnavailable as exc:     # no rcl headers: the python plant only
        pytest.skip(str(exc))


def python_run(cfg, cmds):
    arm = SimulatedArm(cfg)
    q, dq, applied, stamps = [arm.q.copy()], [arm.dq.copy()], [], [arm.stamp_ns]
    for tau in cmds:
        arm.advance(tau)
        q.append(arm.q.copy())
        dq.append(arm.dq.copy())
        applied.append(arm.applied.copy())
        stamps.append(arm.stamp_ns)
    return np.array(q), np.array(dq), np.array(applied), np.array(stamps)


CASES = {
    'paper': {},
    'clip, disturbance, payload step': dict(
        effort_limit=[4.0, 3.0, 30.0], disturbance=[0.7, -0.4, 2.5], disturbance_start=0.1,
        payload_step_time=0.2, payload_step_mass=0.8),
    'payload step at 0, scaled, 1 substep': dict(
        payload_step_time=0.0, payload_step_mass=0.3, mass_scale=1.4, friction_scale=0.5,
        payload=0.2, substeps=1, dt=0.002),
    'joint start, moving, 7 substeps': dict(
        initial_space='joint', initial_position=[0.2, 1.1, 0.8],
        initial_velocity=[0.5, -0.3, 0.1], substeps=7, gravity=3.0, l1=0.25),
}


@pytest.mark.parametrize('case', list(CASES))
def test_the_c_arm_is_simulated_arm_to_1e_9(case):
    cfg = PlantConfig(CASES[case])
    rng = np.random.default_rng(7)
    n = 600
    # commands around gravity compensation with large excursions: the clip engages
    cmds = rng.normal(0.0, 6.0, (n, 3)) + np.array([0.0, 0.0, 9.8])
    cmds[::17] *= 20.0
    qp, dqp, ap, sp = python_run(cfg, cmds)
    qc, dqc, ac, sc = compiled.steps(cfg, cmds)
    assert qc.shape == qp.shape
    np.testing.assert_allclose(qc, qp, rtol=0, atol=1e-9)
    np.testing.assert_allclose(dqc, dqp, rtol=0, atol=1e-9)
    np.testing.assert_allclose(ac, ap, rtol=0, atol=1e-9)
    assert sc.tolist() == sp.tolist()
    # the run moved, and the features under test engaged
    assert np.ptp(qp, axis=0).min() > 1e-3
    limit = np.asarray(cfg.effort_limit)
    if case == 'clip, disturbance, payload step':
        k_on = round(0.1 / cfg.dt)
        np.testing.assert_allclose(ac[:k_on], np.clip(cmds[:k_on], -limit, limit), atol=0)
        np.testing.assert_allclose(ac[k_on:], np.clip(cmds[k_on:], -limit, limit)
                                   + cfg.disturbance, atol=1e-12)
        assert np.any(np.abs(cmds) > limit)


def test_the_payload_step_changes_the_trajectory():
    """A reference that would pass with the step ignored cannot pass this."""
    base = dict(payload_step_time=0.05, payload_step_mass=2.0)
    cmds = np.tile([0.0, 0.0, 9.8], (200, 1))
    with_step = compiled.steps(PlantConfig(base), cmds)[0]
    without = compiled.steps(PlantConfig({**base, 'payload_step_mass': 0.0}), cmds)[0]
    assert np.max(np.abs(with_step - without)) > 1e-3
    np.testing.assert_allclose(with_step, python_run(PlantConfig(base), cmds)[0], atol=1e-9)


@pytest.mark.filterwarnings('ignore::RuntimeWarning')
def test_divergence_stops_at_the_sample_the_python_arm_raises():
    cfg = PlantConfig(dict(effort_limit=[1e12, 1e12, 1e12]))
    cmds = np.full((50, 3), 1e12)
    arm = SimulatedArm(cfg)
    k = 0
    with pytest.raises(PlantDivergedError):
        for tau in cmds:
            k += 1
            arm.advance(tau)
    q, dq, applied, stamps = compiled.steps(cfg, cmds)
    assert q.shape[0] - 1 == k < 50
    np.testing.assert_allclose(q[-1], arm.q, rtol=1e-9)
    assert not (np.all(np.abs(q[-1]) <= 1e3) and np.all(np.abs(dq[-1]) <= 1e4))


LABELS = ['stamp=0', 'stamp=1000000', 'stamp=-0', 'stamp=+12', 'stamp= 12 ', 'stamp=\t7\n',
          'stamp=1_000', 'stamp=1__000', 'stamp=_1', 'stamp=1_', 'stamp=', 'stamp=- 1',
          'stamp=0x10', 'stamp=1e3', 'stamp=007', 'stamp=9223372036854775807',
          'stamp=9223372036854775808', 'stamp=-9223372036854775809', 'stamp=' + '9' * 30,
          'stamp=' + '1' * 4300, 'stamp=' + '1' * 4301, 'stamp=\x1c5\x1f', 'stamp=5\x00',
          'fault', 'fault stamp=5', 'faulty', 'Fault stamp=5', 'joints', '', ' stamp=5',
          'stamp =5', 'STAMP=5', 'stamp=5 stamp=6']


def python_kind(label):
    m = command_msg([0.0, 0.0, 0.0], None)
    m.layout.dim[0].label = label
    if command_is_fault(m):
        return 1, None
    s = command_stamp(m)
    return (0, None) if s is None else (2, s)


def check_label(label):
    kind, stamp, big = compiled.classify(label)
    want, wstamp = python_kind(label)
    assert kind == want, (label, kind, want)
    if kind == 2:
        fits = -2**63 <= wstamp < 2**63
        assert big == (not fits), label
        if fits:
            assert stamp == wstamp, label


@pytest.mark.parametrize('label', LABELS)
def test_labels_are_read_as_command_stamp_reads_them(label):
    if '\x00' in label:
        # a NUL ends the C string (and a ROS string cannot carry one): the C reader sees 5
        assert compiled.classify(label)[:2] == (2, 5)
        return
    check_label(label)


@settings(max_examples=300, deadline=None)
@given(st.text(alphabet=st.sampled_from(list('0123456789_+- \t\nstampe=ful')), max_size=14))
def test_random_ascii_labels_are_read_as_command_stamp_reads_them(tail):
    check_label('stamp=' + tail)
    check_label(tail)


@pytest.mark.parametrize('change,reason', [
    ({'noise_position_std': 0.001}, 'noise_position_std 0.001'),
    ({'noise_velocity_std': 0.02}, 'noise_velocity_std 0.02'),
])
def test_compiled_where_it_cannot_run_is_an_error_and_auto_falls_back(change, reason):
    cfg = PlantConfig(change)
    kind, why = compiled.choose(cfg, 'compiled')
    assert kind == 'error' and reason in why and 'expected both 0' in why
    kind, why = compiled.choose(cfg, 'auto')
    assert kind == 'python' and reason in why
    assert compiled.choose(PlantConfig({}), 'auto')[0] == 'compiled'
    assert compiled.choose(cfg, 'python')[0] == 'python'


def test_a_urdf_model_is_not_run_compiled():
    from types import SimpleNamespace
    why = compiled.unsupported(SimpleNamespace(model='urdf', n=7, noise=(0.0, 0.0)))
    assert "model rrp" in why and "'urdf'" in why
