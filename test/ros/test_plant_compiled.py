"""The plant's 1 kHz loop in C (plant ``hot_path: compiled``, sim_plant/plant_rt.c) against
the python plant, over DDS: the same scripted commander answering each state's stamp gets
the same states (position, velocity, applied effort, stamps), the same /clock and
~/end_effector and the same summary counts from both, to 1e-9; realtime counts late and
missing ticks on both; and the choice: compiled where it cannot run refuses to start naming
why, auto falls back with one INFO line. The rows of docs/safety.md for the plant (fault,
foreign, stale and bad commands, command_timeout, divergence) run on both paths in
test_safety.py (``PlantRig``)."""

import math
import os
import signal
import time

import numpy as np
import pytest
from geometry_msgs.msg import PointStamped
from rosgraph_msgs.msg import Clock
from rosutil import Procs, plant_summary, spin_until
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from ibnlf_ros.core.kinematics import RRPKinematics
from ibnlf_ros.nodes.conversions import command_msg, stamp_ns

pytestmark = [pytest.mark.ros]

COUNTS = ('steps', 'bad_commands', 'stale_answers', 'fault_commands', 'foreign_commands',
          'missing', 'late', 'timeouts', 'resent_states', 'dropped_states', 'dropped_commands')


def law(q, dq, k):
    """The scripted controller: a PD towards a moving point, gravity-ish on q3, and a kick
    every 25 states that the effort limits clip."""
    target = np.array([0.3 * math.sin(0.02 * k), 1.2, 0.9])
    tau = 40.0 * (target - q) - 4.0 * dq + np.array([0.0, 0.0, 9.8])
    if k % 25 == 0:
        tau = tau + np.array([50.0, -50.0, 80.0])
    return tau


class Commander:
    """Answers every state it receives with ``law`` and its stamp; records everything."""

    def __init__(self, ros, answer=lambda k: True):
        self.ros = ros
        self.states, self.clock, self.ee = [], [], []
        self.answer = answer
        n = ros.node
        self.cmd = n.create_publisher(Float64MultiArray, '/effort_controller/commands', 10)
        self.subs = [n.create_subscription(JointState, '/joint_states', self._on_state, 1000),
                     n.create_subscription(Clock, '/clock', self.clock.append, 1000),
                     n.create_subscription(PointStamped, '/plant/end_effector', self.ee.append,
                                           1000)]

    def close(self):
        """No more answers: the next run's commander is alone."""
        for sub in self.subs:
            self.ros.node.destroy_subscription(sub)
        self.ros.node.destroy_publisher(self.cmd)

    def _on_state(self, m):
        k = len(self.states)
        self.states.append(m)
        if self.answer(k):
            q, dq = np.array(m.position), np.array(m.velocity)
            self.cmd.publish(command_msg(law(q, dq, k), stamp_ns(m.header.stamp)))


def run_plant(ros, tmp_path, name, hot_path, params, answer=lambda k: True, timeout=120):
    c = Commander(ros, answer)
    procs = Procs(tmp_path, ros.domain)
    args = ['--ros-args', '-p', f'hot_path:={hot_path}']
    for p in params:
        args += ['-p', p]
    try:
        plant = procs.start(name, 'plant', *args)
        spin_until(ros.executor, lambda: plant.poll() is not None, timeout,
                   f'the {hot_path} plant to finish')
        # what is still on its way to us
        spin_until(ros.executor, lambda: len(c.clock) >= len(c.states) and
                   len(c.ee) >= len(c.states), 10, 'the last /clock and ~/end_effector')
    finally:
        procs.stop_all()
        c.close()
    log = procs.log(name)
    assert plant.returncode == 0, log[-3000:]
    return c, plant_summary(log), log


def arrays(c):
    q = np.array([m.position for m in c.states])
    dq = np.array([m.velocity for m in c.states])
    eff = np.array([m.effort for m in c.states])
    stamps = [stamp_ns(m.header.stamp) for m in c.states]
    return q, dq, eff, stamps


LOCKSTEP = {
    'clip, disturbance, payload step': [
        'duration:=0.3', 'effort_limit:=[6.0, 5.0, 40.0]', 'disturbance:=[0.5, -0.3, 1.5]',
        'disturbance_start:=0.05', 'payload_step_time:=0.1', 'payload_step_mass:=0.7'],
    'injected drops and a delay': [
        'duration:=0.2', 'inject_drop_state_every:=7', 'inject_drop_command_every:=5',
        'inject_state_delay:=0.0005', 'substeps:=2'],
}


@pytest.mark.parametrize('case', list(LOCKSTEP))
def test_lockstep_compiled_gives_the_python_plants_states_to_1e_9(ros, tmp_path, case):
    py, s_py, _ = run_plant(ros, tmp_path, 'python', 'python', LOCKSTEP[case])
    c, s_c, log = run_plant(ros, tmp_path, 'compiled', 'compiled', LOCKSTEP[case])
    assert 'hot_path compiled' in log
    qp, dqp, ep, tp = arrays(py)
    qc, dqc, ec, tc = arrays(c)
    assert len(c.states) == len(py.states) > 100
    assert tc == tp
    np.testing.assert_allclose(qc, qp, rtol=0, atol=1e-9)
    np.testing.assert_allclose(dqc, dqp, rtol=0, atol=1e-9)
    np.testing.assert_allclose(ec, ep, rtol=0, atol=1e-9)
    assert [stamp_ns(m.clock) for m in c.clock] == tc
    ee = np.array([[m.point.x, m.point.y, m.point.z] for m in c.ee])
    np.testing.assert_allclose(ee, RRPKinematics(0.3).fk(qc), rtol=0, atol=1e-12)
    assert {m.header.frame_id for m in c.ee} == {'world'}
    assert [stamp_ns(m.header.stamp) for m in c.ee] == tc
    assert list(c.states[0].name) == ['joint1', 'joint2', 'joint3']
    assert {k: s_c[k] for k in COUNTS} == {k: s_py[k] for k in COUNTS}
    assert set(s_c) == set(s_py)
    assert s_c['sim_time'] == pytest.approx(s_py['sim_time'], abs=1e-12)
    if case == 'injected drops and a delay':
        assert s_c['dropped_states'] > 10 and s_c['dropped_commands'] > 10
    else:
        assert np.max(np.abs(ec)) == pytest.approx(40.0 + 1.5)   # a clipped kick
    assert np.ptp(qc, axis=0).min() > 1e-3


def test_realtime_counts_late_and_missing_and_ends_at_its_duration(ros, tmp_path,
                                                                  plant_hot_path):
    """No answer to the first 50 states (missing, then nothing to hold), then only to the
    even ones: each odd interval is late. The run ends at its duration with status 0."""
    c, s, log = run_plant(ros, tmp_path, 'plant', plant_hot_path,
                          ['mode:=realtime', 'duration:=0.4', 'wait_for_subscribers:=1'],
                          answer=lambda k: k >= 50 and k % 2 == 0)
    assert s['mode'] == 'realtime' and s['steps'] == 400
    assert s['missing'] >= 40
    assert s['late'] >= 100
    assert s['late'] + s['missing'] <= 400
    assert s['late_or_missing_percent'] == pytest.approx(
        100.0 * (s['late'] + s['missing']) / 400)
    for key in ('period_median_ms', 'period_p99_ms', 'period_max_ms'):
        assert s[key] > 0.0 and math.isfinite(s[key])
    assert s['period_median_ms'] <= s['period_p99_ms'] <= s['period_max_ms']
    q, dq, eff, stamps = arrays(c)
    assert stamps == [1_000_000 * k for k in range(len(stamps))]
    assert np.all(np.isfinite(q))
    # a missing interval holds zero: the arm got no effort before the first answer
    assert np.all(eff[1:40] == 0.0)


@pytest.mark.parametrize('asked', ['compiled', 'auto'])
def test_compiled_where_unsupported_refuses_and_auto_falls_back(ros, tmp_path, asked):
    procs = Procs(tmp_path, ros.domain)
    try:
        p = procs.start('plant', 'plant', '--ros-args', '-p', f'hot_path:={asked}',
                        '-p', 'noise_position_std:=0.001', '-p', 'mode:=realtime',
                        '-p', 'duration:=0.01',
                        '-p', 'wait_for_subscribers:=0')
        code = p.wait(60)
    finally:
        procs.stop_all()
    log = procs.log('plant')
    if asked == 'compiled':
        assert code == 2, log
        assert 'plant: hot_path compiled cannot run here' in log
        assert 'noise_position_std 0.001' in log and 'expected both 0' in log
    else:
        assert code == 0, log
        assert 'hot_path auto: python, because the compiled plant has no measurement ' \
               'noise' in log
        assert 'hot_path python' in log
        plant_summary(log)


@pytest.mark.slow
def test_a_reader_stopped_until_the_queue_fills_pauses_the_plant_and_nothing_is_lost(
        ros, tmp_path, monkeypatch):
    """A recorder SIGSTOPped in lockstep until the plant's KEEP_ALL queues (5,000 samples)
    are full: the publish fails, the plant waits and retries (``publish_waits``,
    ``publish_wait_s``, the WARN), and after SIGCONT the run goes on to its end with every
    state in the bag and at the commander.

    The compiled plant only: the 5,000 samples must be sent within Fast DDS's participant
    lease (20 s), after which the stopped reader is dropped from the match and nothing waits
    any more; the python plant under a CI's load sent fewer in that time (a clean-clone run
    saw 7,000 steps and no wait), so on that path the test measured the machine's speed."""
    import rosutil
    from test_ros_lossless import _counts
    plant_hot_path = 'compiled'
    monkeypatch.setattr(rosutil, 'PLANT_HOT_PATH', plant_hot_path)
    procs = Procs(tmp_path, ros.domain)
    bag = tmp_path / 'bag'
    c = Commander(ros)
    steps = 7000
    try:
        rec = procs.start('record', 'record', '-o', str(bag))
        spin_until(ros.executor, lambda: ros.node.count_subscribers('/parameter_events') >= 1,
                   60, 'the recorder')
        plant = procs.start('plant', 'plant', '--ros-args', '-p', f'duration:={steps / 1000}',
                            '-p', 'wait_for_subscribers:=2', '-p', 'start_delay:=2.0',
                            '-p', 'command_timeout:=60.0')
        spin_until(ros.executor, lambda: len(c.states) >= 200, 120, '200 states')
        os.kill(rec.pid, signal.SIGSTOP)
        try:
            spin_until(ros.executor, lambda: 'has not acknowledged the last 5,000 samples'
                       in procs.log('plant') or plant.poll() is not None, 300,
                       'the plant to wait for the stopped recorder')
            waiting_at = len(c.states)
        finally:
            os.kill(rec.pid, signal.SIGCONT)          # never leave it stopped
        spin_until(ros.executor, lambda: plant.poll() is not None, 300, 'the end of the run')
        assert plant.returncode == 0, procs.log('plant')[-3000:]
        time.sleep(1.0)
        assert procs.stop('record') == 0
    finally:
        if procs.procs.get('record') is not None and procs.procs['record'].poll() is None:
            os.kill(procs.procs['record'].pid, signal.SIGCONT)
        procs.stop_all()
        c.close()
    log = procs.log('plant')
    assert f'hot_path {plant_hot_path}' in log
    s = plant_summary(log)
    assert s['steps'] == steps and s['publish_waits'] >= 1 and s['publish_wait_s'] > 0.0, s
    # the pause came mid-run, once 5,000 samples were unacknowledged (Fast DDS acknowledges
    # on its heartbeat: how many of those sent before the stop were acknowledged varies)
    assert 200 < waiting_at < steps, (waiting_at, s)
    assert len(c.states) == steps + 1, (len(c.states), s)
    assert [stamp_ns(m.header.stamp) for m in c.states] == [
        1_000_000 * k for k in range(steps + 1)]
    counts, _ = _counts(bag)
    assert {t: counts.get(t, 0) for t in ('/joint_states', '/clock', '/plant/end_effector')} \
        == {t: steps + 1 for t in ('/joint_states', '/clock', '/plant/end_effector')}
