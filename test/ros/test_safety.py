"""docs/safety.md, row by row, against the real nodes; then fault injection in a running
closed loop. Rows already covered elsewhere are named in the README's "Safety behaviour"."""

import json
import math
import os
import signal
import time

import numpy as np
import pytest
import rosutil
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from repo import ROOT
from rosutil import Procs, plant_summary, spin_until
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from test_ros_controller import JOINTS, KIN, Rig, freeze
from trajectory_msgs.msg import MultiDOFJointTrajectory

from ibnlf_ros.nodes.conversions import command_msg, stamp_ns, trajectory_to_msg

pytestmark = [pytest.mark.ros, pytest.mark.usefixtures("hot_path")]
PAPER = str(ROOT / 'config' / 'scenarios' / 'paper.yaml')
WARN, ERROR = DiagnosticStatus.WARN, DiagnosticStatus.ERROR


@pytest.fixture
def rig(ros, tmp_path):
    r = Rig(ros, tmp_path)
    yield r
    r.procs.stop_all()


def wait_diag(rig, level, text, timeout=30.0):
    spin_until(rig.ros.executor, lambda: any(text in m for m in rig.diag_messages(level)),
               timeout, f'a diagnostic {level} containing {text!r}')


def test_row_nonincreasing_stamps_no_adaptation_step_no_division(rig):
    rig.send_reference()
    rig.state(dq=(0.3, 0.2, 0.1))
    a = rig.state(dq=(0.3, 0.2, 0.1))
    b = rig.state(dq=(0.3, 0.2, 0.1), dt_ns=0)            # the same stamp again
    c = rig.state(dq=(0.3, 0.2, 0.1), dt_ns=-5_000_000)   # a stamp 5 ms back
    assert np.all(np.isfinite([a, b, c]))
    # no adaptation step: the command repeats exactly (only the adaptation would move it)
    assert np.array_equal(b, c)
    wait_diag(rig, WARN, 'stamps not increasing')


def test_row_long_gap_caps_the_adaptation_step_and_warns(rig):
    rig.send_reference()
    rig.state(dq=(0.3, 0.2, 0.1))
    tau = rig.state(dq=(0.3, 0.2, 0.1), dt_ns=500_000_000)     # 0.5 s: capped to 10 ms
    assert np.all(np.isfinite(tau))
    wait_diag(rig, WARN, 'adaptation step capped')


def test_row_stale_state_gives_the_fault_action(ros, tmp_path):
    r = Rig(ros, tmp_path, 'state_timeout:=0.2')
    try:
        r.send_reference()
        r.state()
        n = len(r.cmds)
        spin_until(ros.executor, lambda: len(r.cmds) > n, 30, 'the fault command')
        assert list(r.cmds[-1].data) == [0.0, 0.0, 0.0]
        wait_diag(r, ERROR, 'stale state')
        tau = r.state()                                    # recovers by itself
        assert np.any(tau != 0.0)
    finally:
        r.procs.stop_all()


@pytest.mark.parametrize('x_out', [[0.26, 0.64, 0.84], [-0.3, 0.7, 0.9], [0.1, 1.35, 0.3]])
def test_row_outside_the_barrier_bounded_push_back_error_and_count(ros, tmp_path, x_out):
    r = Rig(ros, tmp_path, 'effort_limit:=[40.0, 30.0, 20.0]')
    try:
        r.send_reference()
        q = KIN.ik(np.array(x_out))
        tau = r.state(q=q)
        lim = np.array([40.0, 30.0, 20.0])
        assert np.all(np.isfinite(tau)) and np.max(np.abs(tau) / lim) == pytest.approx(1.0)
        wait_diag(r, ERROR, 'bound reached')
        spin_until(ros.executor, lambda: any(v != '0' for v in [
            kv.value for d in r.diags for s in d.status for kv in s.values
            if kv.key == 'violations']), 30, 'the violation count')
    finally:
        r.procs.stop_all()


def _bad_refs():
    ok = np.array([[0.2, 0.6, 0.8], [0.2, 0.7, 0.8]])
    t = np.array([0.0, 1.0])
    out = trajectory_to_msg(0, t, ok + [0.1, 0, 0], 0 * ok, 0 * ok)           # x1 = 0.3 > kc
    empty = MultiDOFJointTrajectory()
    nan = trajectory_to_msg(0, t, ok, 0 * ok, 0 * ok)
    nan.points[1].transforms[0].translation.y = math.nan
    back = trajectory_to_msg(0, t[::-1].copy(), ok, 0 * ok, 0 * ok)
    notf = trajectory_to_msg(0, t, ok, 0 * ok, 0 * ok)
    notf.points[0].transforms = []
    return [(out, 'leaves the constraint set'), (empty, 'no points'), (nan, 'finite'),
            (back, 'increase strictly'), (notf, 'no transforms')]


@pytest.mark.parametrize('case', range(5))
def test_row_bad_reference_is_refused_and_the_previous_kept(rig, case):
    msg, reason = _bad_refs()[case]
    rig.send_reference()
    freeze(rig)
    before = rig.state()
    rig.ref_pub.publish(msg)
    wait_diag(rig, WARN, reason)
    assert any('previous one kept' in m for m in rig.diag_messages(WARN))
    assert np.array_equal(rig.state(), before)


def test_row_saturation_clips_warns_and_stops_windup(ros, tmp_path):
    r = Rig(ros, tmp_path, 'effort_limit:=[2.0, 2.0, 2.0]')
    try:
        r.send_reference()
        for _ in range(5):
            tau = r.state(dq=(1.0, 1.0, 1.0))
            assert np.all(np.abs(tau) <= 2.0)
        assert np.max(np.abs(tau)) == pytest.approx(2.0)
        a, b = r.state(dq=(1.0, 1.0, 1.0)), r.state(dq=(1.0, 1.0, 1.0))
        assert np.array_equal(a, b)              # no adaptation while saturated
        wait_diag(r, WARN, 'saturating')
    finally:
        r.procs.stop_all()


def test_row_the_node_survives_a_burst_of_bad_messages(rig):
    rig.send_reference()
    bad = JointState(name=JOINTS, position=[math.nan] * 3, velocity=[0.0] * 3)
    for i in range(200):
        bad.header.stamp.nanosec = 1000 * i
        rig.state_pub.publish(bad)
    time.sleep(0.5)
    assert rig.procs.procs['controller'].poll() is None
    assert np.all(np.isfinite(rig.state()))
    assert all(np.all(np.isfinite(c.data)) for c in rig.cmds)


class PlantRig:
    """A lockstep plant and a test node playing the controller. There is no controller
    here: the module's ``hot_path`` parametrisation runs the plant's own loop on each path
    (python, and compiled: sim_plant/plant_rt.c), so every plant row holds on both."""

    def __init__(self, ros, tmp_path, *params):
        self.ros = ros
        self.procs = Procs(tmp_path, ros.domain)
        # no scenario file: a node's section would beat these -p overrides; the defaults are
        # the paper's arm anyway
        args = ['--ros-args', '-p', 'command_timeout:=0.5', '-p',
                f'hot_path:={rosutil.HOT_PATH or "python"}']
        for p in params:
            args += ['-p', p]
        self.states = []
        ros.node.create_subscription(JointState, '/joint_states', self.states.append, 100)
        self.cmd = ros.node.create_publisher(Float64MultiArray, '/effort_controller/commands', 10)
        self.procs.start('plant', 'plant', *args)
        # the first state, and the plant's command reader matched (a command published
        # before that goes to nobody)
        spin_until(ros.executor, lambda: len(self.states) >= 1 and
                   self.cmd.get_subscription_count() >= 1, 30, 'the first state')
        assert f'hot_path {rosutil.HOT_PATH or "python"}' in self.procs.log('plant')

    def send(self, data, step=True, stamp='last', fault=False):
        """Publish a command, by default the answer to the last state (its stamp), and say
        whether the plant stepped (sent a new state). A step is waited for up to 30 s (or
        until the plant exits); that none comes can only be watched for a while: with
        ``step=False`` for 0.3 s."""
        n = len(self.states)
        if stamp == 'last':
            stamp = stamp_ns(self.states[-1].header.stamp)
        self.cmd.publish(command_msg(data, stamp, fault=fault))
        plant = self.procs.procs['plant']
        end = time.monotonic() + (30.0 if step else 0.3)
        while time.monotonic() < end and len(self.states) == n and \
                (not step or plant.poll() is None):
            self.ros.executor.spin_once(timeout_sec=0.01)
        return len(self.states) > n


def test_lockstep_integrates_only_the_answer_carrying_the_state_stamp(ros, tmp_path):
    """Unstamped commands (another publisher), fault commands and answers to an older state
    are counted and never integrated; only the answer with the state's stamp steps."""
    pr = PlantRig(ros, tmp_path, 'duration:=0.002', 'command_timeout:=5.0')
    try:
        first = stamp_ns(pr.states[-1].header.stamp)
        assert not pr.send([5.0, 5.0, 5.0], stamp=None, step=False)    # foreign: ignored
        assert not pr.send([0.0, 0.0, 0.0], fault=True, step=False)    # the fault action
        assert not pr.send([1.0, 1.0, 1.0], stamp=first - 1_000_000,   # an older state's
                           step=False)
        assert pr.send([0.0, 0.0, 0.0])                              # the answer: a step
        assert stamp_ns(pr.states[-1].header.stamp) == first + 1_000_000
        assert not pr.send([0.0, 0.0, 0.0], stamp=first, step=False)   # answered already
        assert pr.send([0.0, 0.0, 0.0])                              # t = 2 ms: the end
        pr.send([0.0, 0.0, 0.0])                                     # answers the last state
        assert pr.procs.wait('plant', 30) == 0
    finally:
        pr.procs.stop_all()
    s = plant_summary(pr.procs.log('plant'))
    assert (s['foreign_commands'], s['fault_commands'], s['steps']) == (1, 1, 2)
    assert s['stale_answers'] == 2


def test_row_plant_ignores_and_counts_bad_commands_never_integrating_nan(ros, tmp_path):
    pr = PlantRig(ros, tmp_path, 'duration:=0.003', 'command_timeout:=5.0')
    try:
        assert not pr.send([1.0, 2.0], step=False)         # wrong length: no step
        assert not pr.send([1.0, math.nan, 0.0], step=False)   # NaN: no step
        assert not pr.send([math.inf, 0.0, 0.0], step=False)
        assert all(np.all(np.isfinite(s.position)) for s in pr.states)
        assert pr.send([0.0, 0.0, 0.0])                    # a good one steps
        assert pr.send([0.0, 0.0, 0.0])
        assert pr.send([0.0, 0.0, 0.0])
        pr.send([0.0, 0.0, 0.0])                           # the answer to the last state
        assert pr.procs.wait('plant', 30) == 0
    finally:
        pr.procs.stop_all()
    s = plant_summary(pr.procs.log('plant'))
    assert s['bad_commands'] == 3 and s['steps'] == 3
    assert 'command ignored: expected 3 finite efforts' in pr.procs.log('plant')


def test_row_plant_reports_a_missing_controller_and_does_not_integrate(ros, tmp_path):
    diags = []
    ros.node.create_subscription(DiagnosticArray, '/diagnostics', diags.append, 100)
    pr = PlantRig(ros, tmp_path)

    def missing():
        return [dict((kv.key, kv.value) for kv in st.values) for m in diags for st in m.status
                if st.level == ERROR and st.message == 'no command for the state at t = '
                '0.000000 s: controller missing']
    try:
        time.sleep(1.5)
        spin_until(ros.executor, lambda: len(pr.states) >= 2, 30, 'the resent state')
        # the same state again: nothing was integrated with a stale command
        assert pr.states[-1].header.stamp == pr.states[0].header.stamp
        assert list(pr.states[-1].position) == list(pr.states[0].position)
        spin_until(ros.executor, missing, 30, 'the ERROR diagnostic of the timeout')
    finally:
        pr.procs.stop_all()
    values = missing()[-1]
    assert values['hot_path'] == (rosutil.HOT_PATH or 'python')
    assert int(values['timeouts']) >= 1 and values['steps'] == '0'
    log = pr.procs.log('plant')
    assert 'no command answered the state at t = 0.000000 s within 0.5 s' in log
    assert plant_summary(log)['timeouts'] >= 1


def test_row_plant_divergence_stops_with_the_time_and_state(ros, tmp_path):
    pr = PlantRig(ros, tmp_path, 'effort_limit:=[1.0e12, 1.0e12, 1.0e12]')
    try:
        for _ in range(20):
            if pr.procs.procs['plant'].poll() is not None:
                break
            pr.send([1e12, 1e12, 1e12])
        assert pr.procs.wait('plant', 30) == 1
    finally:
        pr.procs.stop_all()
    log = pr.procs.log('plant')
    assert 'plant state diverged at t = ' in log and 'q = [' in log and 'dq = [' in log


# -- fault injection in a running closed loop --------------------------------------------

@pytest.fixture
def procs(ros, tmp_path):
    """The test's processes, ended in teardown whatever the test's outcome."""
    p = Procs(tmp_path, ros.domain)
    try:
        yield p
    finally:
        p.stop_all()


def _loop(ros, procs, tmp_path, duration, plant=(), controller_wall=False):
    bag = tmp_path / 'bag'
    procs.start('record', 'record', '-o', str(bag))
    spin_until(ros.executor, lambda: ros.node.count_subscribers('/parameter_events') >= 1, 30,
               'the recorder')
    procs.start('reference', 'reference', '--ros-args', '--params-file', PAPER, '-p',
                f'duration:={duration}', '-p', 'use_sim_time:=true')
    procs.start('controller', 'controller', '--ros-args', '--params-file', PAPER, '-p',
                'use_sim_time:=true', '-p', 'state_timeout:=0.5', '-p', 'lossless_outputs:=true')
    spin_until(ros.executor, lambda: ros.node.count_subscribers(
        '/ibnlf_controller/controller_state') >= 1, 30, 'recorder on the controller')
    time.sleep(1.0)
    args = ['--ros-args', '--params-file', PAPER, '-p', f'duration:={duration}', '-p',
            'wait_for_subscribers:=2', '-p', 'start_delay:=2.0']
    for p in plant:
        args += ['-p', p]
    procs.start('plant', 'plant', *args)
    return procs, bag


def _analyse(procs, bag, tmp_path):
    from ibnlf_ros.analysis.analyze import load_run
    run = load_run(bag)
    kc = np.array([0.25, 1.3, 1.3])
    return run, int(np.count_nonzero(np.any(np.abs(run['x']) >= kc, axis=1)))


def test_injected_faults_never_violate_the_constraint(ros, procs, tmp_path):
    procs, bag = _loop(ros, procs, tmp_path, 3.0, plant=[
        'inject_drop_state_every:=7', 'inject_drop_command_every:=11',
        'noise_position_std:=0.0005', 'noise_velocity_std:=0.005', 'noise_seed:=3',
        'payload_step_time:=1.0', 'payload_step_mass:=0.5',
        'disturbance:=[2.0, -1.0, 3.0]', 'disturbance_start:=1.5'])
    assert procs.wait('plant', 300) == 0, procs.log('plant')
    time.sleep(0.5)
    procs.stop_all()
    s = plant_summary(procs.log('plant'))
    assert s['dropped_states'] > 300 and s['dropped_commands'] > 200
    run, violations = _analyse(procs, bag, tmp_path)
    assert violations == 0
    assert np.all(np.isfinite(run['tau'])) and np.max(np.abs(run['tau'])) <= 1000.0
    assert run['t'][-1] > 2.9


def test_delayed_states_in_wall_time_trip_the_stale_fault_and_recover(ros, procs, tmp_path):
    procs.start('reference', 'reference', '--ros-args', '--params-file', PAPER)
    procs.start('controller', 'controller', '--ros-args', '--params-file', PAPER, '-p',
                'state_timeout:=0.05')
    cmds = []
    ros.node.create_subscription(Float64MultiArray, '/effort_controller/commands',
                                 cmds.append, 1000)
    spin_until(ros.executor, lambda: ros.node.count_subscribers('/joint_states') >= 1, 30,
               'the controller')
    time.sleep(1.0)
    procs.start('plant', 'plant', '--ros-args', '--params-file', PAPER, '-p', 'duration:=0.02',
                '-p', 'inject_state_delay:=0.1')
    end = time.monotonic() + 60
    while procs.procs['plant'].poll() is None and time.monotonic() < end:
        ros.executor.spin_once(timeout_sec=0.01)
    assert procs.procs['plant'].returncode == 0, procs.log('plant')
    procs.stop_all()
    zeros = [c for c in cmds if list(c.data) == [0.0, 0.0, 0.0]]
    answers = [c for c in cmds if c.layout.dim and c.layout.dim[0].label.startswith('stamp=')]
    assert zeros and len(answers) >= 20                       # fault action, then recovery
    assert all(np.all(np.isfinite(c.data)) for c in cmds)
    assert 'stale state' in procs.log('controller')


def test_controller_killed_and_restarted_mid_run(ros, procs, tmp_path):
    """SIGKILL the controller mid-run: the lockstep plant integrates nothing meanwhile and
    reports it; a new controller takes over and the run completes in the box, recorded to
    its end. The plant is paused (SIGSTOP) while the new controller comes up and the
    recorder discovers its publishers, so that its first samples are not lost to discovery
    (a CI run recorded nothing after the kill: the compiled pair ran the last 2 s of sim
    time before the recorder had matched the new publishers)."""
    procs, bag = _loop(ros, procs, tmp_path, 3.0, plant=['command_timeout:=0.5'])
    from rosgraph_msgs.msg import Clock
    t = [0.0]
    ros.node.create_subscription(Clock, '/clock', lambda m: t.__setitem__(
        0, m.clock.sec + 1e-9 * m.clock.nanosec), 10)
    spin_until(ros.executor, lambda: t[0] >= 1.0, 120, 'sim time 1 s')
    ctl = procs.procs['controller']
    os.killpg(ctl.pid, signal.SIGKILL)
    ctl.wait(10)
    t_kill = t[0]
    spin_until(ros.executor, lambda: 'no command answered' in procs.log('plant'), 30,
               'the plant to report the dead controller')
    assert t[0] - t_kill < 0.05                              # nothing integrated meanwhile
    plant = procs.procs['plant']
    topics = ('/ibnlf_controller/controller_state', '/effort_controller/commands')

    def gids(topic):      # the killed controller's endpoints may stay in the graph a while
        return {bytes(i.endpoint_gid) for i in ros.node.get_publishers_info_by_topic(topic)}

    old = {n: gids(n) for n in topics}
    os.kill(plant.pid, signal.SIGSTOP)
    try:
        procs.start('controller2', 'controller', '--ros-args', '--params-file', PAPER, '-p',
                    'use_sim_time:=true', '-p', 'effort_limit:=[1000.0, 1000.0, 1000.0]',
                    '-p', 'lossless_outputs:=true')
        spin_until(ros.executor, lambda: 'active: publishing efforts' in procs.log(
            'controller2'), 60, 'the new controller active')
        spin_until(ros.executor, lambda: all(gids(n) - old[n] for n in topics), 30,
                   "the new controller's publishers in the graph")
        end = time.monotonic() + 1.0                 # the recorder matches them too
        while time.monotonic() < end:
            ros.executor.spin_once(timeout_sec=0.05)
    finally:
        os.kill(plant.pid, signal.SIGCONT)
    assert procs.wait('plant', 300) == 0, procs.log('plant')
    time.sleep(0.5)
    procs.stop_all()
    s = plant_summary(procs.log('plant'))
    assert s['timeouts'] >= 1 and s['bad_commands'] == 0
    run, violations = _analyse(procs, bag, tmp_path)
    assert violations == 0
    assert np.all(np.isfinite(run['tau'])) and np.max(np.abs(run['tau'])) <= 1000.0
    assert run['t'][-1] > 2.9
    (tmp_path / 'summary.json').write_text(json.dumps(s))
