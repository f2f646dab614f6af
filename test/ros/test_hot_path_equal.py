"""hot_path compiled against hot_path python on the same states: the same JointState
sequence (stamps, positions, velocities, a reference, a frozen stretch, a reset, a gain
change, a capped gap) fed to a controller of each kind in turn; the commands, matched by the
stamp they answer, agree to 1e-9, and so do the ~/controller_state messages of every third
sample (state_decimation 3): the compiled path's drain publishes a batch at once, the python
path each sample as it steps. The python path is held to IblfController.step by
test_ros_controller; the compiled path's step to it by test/integration/test_step_one.py."""

import numpy as np
import pytest
import rosutil
from rcl_interfaces.srv import SetParametersAtomically
from rosutil import spin_until
from sensor_msgs.msg import JointState
from std_srvs.srv import SetBool, Trigger
from test_ros_controller import Q0, Rig, _dparam

from ibnlf_ros.state_layout import STATE_LABELS

DECIMATION = 3
SAMPLES = 160

pytestmark = pytest.mark.ros


# general's network (config/scenarios/general.yaml): the rigid-body regressor with one theta,
# no adaptation while a brake acts or while ||z|| >= adaptation_max_error; 0.27 m here, so
# that these states (||z|| about 0.24-0.29 m from the reference) adapt on some samples and
# not on others
REGRESSOR = ('nn.basis:=regressor_shared', 'gamma:=[300.0, 300.0, 300.0]',
             'sigma:=[0.0003, 0.0003, 0.0003]', 'nn.velocity_scale:=1.5',
             'nn.acceleration_scale:=3.0', 'nn.factor_limit:=10.0',
             'adaptation_freeze:=brakes', 'adaptation_max_error:=0.27')

# general-lattice's kind of network, smaller: the structured basis on a 2 x 4 x 4 lattice
LATTICE = ('nn.basis:=structured', 'nn.lattice:=[2, 4, 4]', 'gamma:=[2000.0, 2000.0, 2000.0]',
           'sigma:=[0.00001, 0.00001, 0.00001]',
           'nn.factor_limit:=3.0', 'adaptation_freeze:=brakes')


def run(ros, tmp_path, monkeypatch, hot_path, params=()):
    monkeypatch.setattr(rosutil, 'HOT_PATH', hot_path)
    (tmp_path / hot_path).mkdir()
    rig = Rig(ros, tmp_path / hot_path, f'state_decimation:={DECIMATION}', *params)
    states = []
    sub = rig.ros.node.create_subscription(JointState, '/ibnlf_controller/controller_state',
                                           states.append, 1000)
    rng = np.random.default_rng(11)
    out = {}
    try:
        # matched before the first state: the state topic is volatile
        spin_until(rig.ros.executor, lambda: sub.get_publisher_count() > 0, 30,
                   'the controller_state publisher')
        rig.send_reference((0.2, 0.9, 0.8))
        freeze = rig.ros.node.create_client(SetBool, '/ibnlf_controller/freeze_adaptation')
        reset = rig.ros.node.create_client(Trigger, '/ibnlf_controller/reset_adaptation')
        for k in range(SAMPLES):
            if k == 60:
                assert rig.call(freeze, SetBool.Request(data=True)).success
            if k == 80:
                assert rig.call(freeze, SetBool.Request(data=False)).success
            if k == 100:
                assert rig.call(reset, Trigger.Request()).success
            if k == 120:
                res = rig.call(rig.set_atomic, SetParametersAtomically.Request(parameters=[
                    _dparam('kw', [300.0, 30.0, 30.0])]))
                assert res.result.successful, res.result.reason
            q = Q0 + 0.02 * np.sin(0.1 * k + np.arange(3))
            dq = rng.normal(0.0, 0.3, 3)
            dt_ns = 30_000_000 if k == 140 else 1_000_000        # one capped gap
            t_ns = rig.t_ns + dt_ns                              # the state's stamp
            out[t_ns] = rig.state(q=q, dq=dq, dt_ns=dt_ns)
        # the compiled path's drain publishes within 10 ms of the samples
        spin_until(rig.ros.executor, lambda: len(states) >= SAMPLES // DECIMATION, 30,
                   f'{SAMPLES // DECIMATION} controller_state messages')
    finally:
        rig.procs.stop_all()
    shown = {m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec:
             (tuple(m.name), np.array(m.position)) for m in list(states)}
    return out, shown


@pytest.mark.parametrize('network', ['rbf', 'regressor', 'lattice'])
def test_compiled_and_python_commands_are_equal_on_the_same_states(ros, tmp_path,
                                                                   monkeypatch, network):
    """The node's default RBF network, general's regressor (REGRESSOR) and a structured
    lattice (LATTICE; until 2026-12-25 the compiled node could not configure either: it asked
    its core for a numpy basis it does not have)."""
    params = {'rbf': (), 'regressor': REGRESSOR, 'lattice': LATTICE}[network]
    py, py_states = run(ros, tmp_path, monkeypatch, 'python', params)
    c, c_states = run(ros, tmp_path, monkeypatch, 'compiled', params)
    assert sorted(py) == sorted(c) and len(py) == SAMPLES
    a = np.array([py[t] for t in sorted(py)])
    b = np.array([c[t] for t in sorted(c)])
    err = np.abs(a - b) / np.maximum(1.0, np.abs(a))
    assert err.max() <= 1e-9, f'largest difference {err.max():.3g} at sample {err.argmax() // 3}'
    # the sequence exercised the law: the commands move (learning, gains), not one constant
    assert np.ptp(a, axis=0).min() > 1e-3
    # the state of every third sample, the same samples and values on both paths
    stamps = sorted(py)
    want = stamps[DECIMATION - 1::DECIMATION]
    assert sorted(py_states) == want, 'python: every third sample, stamped with its state'
    assert sorted(c_states) == want, 'compiled: every third sample, stamped with its state'
    # the network learned on both paths (with REGRESSOR's 0.27 m, frozen between, too)
    wn = STATE_LABELS.index('weight_norms.x')
    norms = np.array([c_states[t][1][wn] for t in want])
    assert norms.max() > 0.0, network
    if network == 'regressor':          # frozen where ||z|| >= 0.27: some steps keep W
        assert np.count_nonzero(np.diff(norms[:15]) == 0.0) > 0, norms[:15]
    for t in want:
        assert py_states[t][0] == c_states[t][0] == STATE_LABELS
        u, v = py_states[t][1], c_states[t][1]
        err = np.abs(u - v) / np.maximum(1.0, np.abs(u))
        assert err.max() <= 1e-9, (t, STATE_LABELS[int(err.argmax())], u[err.argmax()],
                                   v[err.argmax()])
