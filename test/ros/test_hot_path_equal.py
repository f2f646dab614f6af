"""hot_path compiled against hot_path python on the same states: the same JointState
sequence (stamps, positions, velocities, a reference, a frozen stretch, a reset, a gain
change, a capped gap) fed to a controller of each kind in turn; the commands, matched by the
stamp they answer, agree to 1e-9. The python path is held to IblfController.step by
test_ros_controller; the compiled path's step to it by test/integration/test_step_one.py."""

import numpy as np
import pytest
import rosutil
from rcl_interfaces.srv import SetParametersAtomically
from std_srvs.srv import SetBool, Trigger
from test_ros_controller import Q0, Rig, _dparam

pytestmark = pytest.mark.ros


def run(ros, tmp_path, monkeypatch, hot_path):
    monkeypatch.setattr(rosutil, 'HOT_PATH', hot_path)
    (tmp_path / hot_path).mkdir()
    rig = Rig(ros, tmp_path / hot_path)
    rng = np.random.default_rng(11)
    out = {}
    try:
        rig.send_reference((0.2, 0.9, 0.8))
        freeze = rig.ros.node.create_client(SetBool, '/ibnlf_controller/freeze_adaptation')
        reset = rig.ros.node.create_client(Trigger, '/ibnlf_controller/reset_adaptation')
        for k in range(160):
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
            out[rig.t_ns + dt_ns] = rig.state(q=q, dq=dq, dt_ns=dt_ns)
    finally:
        rig.procs.stop_all()
    return out


def test_compiled_and_python_commands_are_equal_on_the_same_states(ros, tmp_path,
                                                                   monkeypatch):
    py = run(ros, tmp_path, monkeypatch, 'python')
    c = run(ros, tmp_path, monkeypatch, 'compiled')
    assert sorted(py) == sorted(c) and len(py) == 160
    a = np.array([py[t] for t in sorted(py)])
    b = np.array([c[t] for t in sorted(c)])
    err = np.abs(a - b) / np.maximum(1.0, np.abs(a))
    assert err.max() <= 1e-9, f'largest difference {err.max():.3g} at sample {err.argmax() // 3}'
    # the sequence exercised the law: the commands move (learning, gains), not one constant
    assert np.ptp(a, axis=0).min() > 1e-3
