"""Learned weights through the controller node over DDS: ~/save_weights writes the weights the
node has, a matching weights_file is loaded at configure (the next command is the law's from
those weights), a file of another controller is refused at configure naming the difference,
and the node stays unconfigured (docs/topics.md, docs/parameters.md)."""

import numpy as np
import pytest
from rosutil import call_service, spin_until
from std_srvs.srv import Trigger
from test_ros_controller import Q0, Rig
from test_ros_runtime import _lifecycle

from ibnlf_ros.core.controller import IblfController
from ibnlf_ros.core.kinematics import RRPKinematics
from ibnlf_ros.core.weights import load_into, read_weights, write_weights
from ibnlf_ros.params.controller import controller_params_from, weights_identity

pytestmark = [pytest.mark.ros, pytest.mark.usefixtures("hot_path")]
VALUES = {'effort_limit': [1000.0] * 3}
X_REF = [0.2, 0.9, 0.8]
DQ = (0.3, -0.2, 0.1)


def _save(rig):
    client = rig.ros.node.create_client(Trigger, '/ibnlf_controller/save_weights')
    return call_service(rig.ros.executor, client, Trigger.Request())


def _offline(steps, weights=None):
    """The law offline on the rig's samples: the first at dt = 0, then 1 ms apart."""
    core = IblfController(controller_params_from(VALUES))
    if weights is not None:
        load_into(core, *weights)
    tau = None
    for k in range(steps):
        tau, _ = core.step(Q0, DQ, X_REF, [0.0] * 3, [0.0] * 3, 0.0 if k == 0 else 1e-3)
    return core, tau


def test_save_weights_then_a_weights_file_at_configure(ros, tmp_path, monkeypatch):
    home = tmp_path / 'ros-home'
    monkeypatch.setenv('ROS_HOME', str(home))
    rig = Rig(ros, tmp_path)
    try:
        rig.send_reference(X_REF)
        for _ in range(30):
            rig.state(dq=DQ)
        res = _save(rig)
        default = home / 'ibnlf_ros' / 'ibnlf_controller.weights.npz'
        assert res.success, res.message
        assert res.message.endswith(f'after 30 samples to {default}'), res.message
        identity = weights_identity(VALUES, RRPKinematics())
        saved = read_weights(default, identity)
        core, _ = _offline(30)
        # the weights the node had after its 30th sample: the law's, offline, to rounding
        assert np.abs(saved.W).max() > 0.0
        assert np.allclose(saved.W, core.state.W[0], rtol=1e-9, atol=1e-15)
        assert np.allclose(saved.p_hat, core.state.p_hat[0], rtol=1e-9, atol=1e-15)
        assert saved.info['samples'] == 30
    finally:
        rig.procs.stop_all()

    # a new node starts from that file: its first command is the law's from those weights
    mine = tmp_path / 'mine.npz'
    mine.write_bytes(default.read_bytes())
    (tmp_path / 'second').mkdir()
    rig = Rig(ros, tmp_path / 'second', f'weights_file:={mine}')
    try:
        assert _lifecycle(rig) == 'active'
        rig.send_reference(X_REF)
        tau = rig.state(dq=DQ)
        _, want = _offline(1, (saved.W, saved.p_hat))
        _, cold = _offline(1)
        assert np.allclose(tau, want, rtol=1e-9)
        assert not np.allclose(tau, cold, rtol=1e-6)          # the weights made a difference
        assert f'W_hat and p_hat from {mine}' in rig.procs.log('controller')
        # ~/save_weights now writes to weights_file
        res = _save(rig)
        assert res.success and res.message.endswith(f'after 1 samples to {mine}'), res.message
        again = read_weights(mine, identity)
        assert again.info['weights_file_at_configure'] == str(mine)
    finally:
        rig.procs.stop_all()


def test_a_weights_file_of_another_controller_is_refused_at_configure(ros, tmp_path):
    # saved by a controller with another basis (400 nodes) running another law (blf)
    other = dict(VALUES, **{'nn.nodes': 400})
    identity = weights_identity(other, RRPKinematics(), law='blf')
    path = write_weights(tmp_path / 'other.npz', np.ones((3, 400)), [0.1] * 3, identity)
    rig = Rig(ros, tmp_path, f'weights_file:={path}')
    try:
        assert _lifecycle(rig) == 'unconfigured'
        spin_until(ros.executor, lambda: 'autostart failed' in rig.procs.log('controller'),
                   30, 'the refusal in the log')
        log = rig.procs.log('controller')
        assert 'configure failed: weights file' in log and 'not loaded' in log
        for diff in ('law: file "blf", expected "iblf"',
                     'basis.nodes: file 400, expected 512',
                     'basis.features: file 400, expected 512'):
            assert diff in log, log
        assert 'the controller stays unconfigured' in log
        # nothing was loaded: there are no weights to save
        res = _save(rig)
        assert not res.success and 'not configured' in res.message, res.message
    finally:
        rig.procs.stop_all()

