"""The node runtime as users meet it: one node per executable, remaps, Ctrl-C at any
moment, the controller's lifecycle, the steady-clock stale check, stamp jumps, and a
parameter set judged together with a reference (issue 9, docs/history.md)."""

import re
import signal
import time
from pathlib import Path

import numpy as np
import pytest
import rosutil
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetState
from rcl_interfaces.msg import ParameterEvent
from rcl_interfaces.srv import ListParameters, SetParametersAtomically
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rosutil import Procs, call_service, spin_until
from test_ros_controller import JOINTS, Q0, Rig, _dparam, freeze

from ibnlf_ros.nodes.conversions import command_stamp, stamp_ns

pytestmark = [pytest.mark.ros, pytest.mark.usefixtures("hot_path")]


@pytest.fixture
def rig(ros, tmp_path):
    r = Rig(ros, tmp_path)
    yield r
    r.procs.stop_all()


def _nodes(ros):
    return {(ns.rstrip('/') + '/' + n) for n, ns in ros.node.get_node_names_and_namespaces()}


def _spin(ros, seconds):
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        ros.executor.spin_once(timeout_sec=0.02)


# -- one node per executable -------------------------------------------------------------
@pytest.mark.parametrize('exe,default,extra', [
    ('controller', 'ibnlf_controller', []),
    ('plant', 'plant', ['-p', 'mode:=realtime']),
    ('reference', 'reference', []),
    ('record', 'recorder', None),
])
def test_each_executable_is_one_node_and_remaps_rename_it(ros, tmp_path, exe, default, extra):
    procs = Procs(tmp_path, ros.domain)
    pre = ['-o', str(tmp_path / 'bag')] if extra is None else []
    if exe == 'plant':           # the plant's own loop on the module's hot_path as well
        extra = [*extra, '-p', f'hot_path:={rosutil.HOT_PATH or "python"}']
    try:
        procs.start(exe, exe, *pre, '--ros-args', *(extra or []),
                    '-r', '__node:=renamed', '-r', '__ns:=/arm')
        spin_until(ros.executor, lambda: '/arm/renamed' in _nodes(ros), 30, 'the node')
        _spin(ros, 1.0)                       # a twin would have appeared by now
        mine = {n for n in _nodes(ros) if n != '/ibnlf_test'}
        assert mine == {'/arm/renamed'}, f'{exe} shows {mine}'
        if exe == 'plant':       # ~/end_effector resolves on the renamed node (C or rclpy)
            pubs = ros.node.get_publisher_names_and_types_by_node('renamed', '/arm')
            assert {'/arm/renamed/end_effector', '/joint_states', '/clock'} <= \
                {name for name, _ in pubs}, pubs
        # parameter introspection answers (a twin without services made it time out)
        client = ros.node.create_client(ListParameters, '/arm/renamed/list_parameters')
        res = call_service(ros.executor, client, ListParameters.Request())
        assert 'use_sim_time' in res.result.names
    finally:
        procs.stop_all()


# -- Ctrl-C and SIGTERM at any moment ---------------------------------------------------------
@pytest.fixture
def streaming_plant(ros, tmp_path):
    """A realtime plant streaming /joint_states at 1 kHz: the other node that must go on."""
    procs = Procs(tmp_path, ros.domain)
    procs.start('plant', 'plant', '--ros-args', '-p', 'mode:=realtime',
                '-p', 'wait_for_subscribers:=0')
    try:
        yield procs
    finally:
        procs.stop_all()


def _catches_sigterm(pid):
    """The process has a SIGTERM handler (ibnlf_ros.entry installs its own first thing;
    Python's default would just end it)."""
    try:
        for line in Path(f'/proc/{pid}/status').read_text().splitlines():
            if line.startswith('SigCgt:'):
                return bool(int(line.split()[1], 16) >> (signal.SIGTERM - 1) & 1)
    except OSError:
        pass
    return False


@pytest.mark.parametrize('exe', ['controller', 'reference', 'record'])
def test_sigint_and_sigterm_at_any_moment_exit_0_without_a_traceback(
        ros, tmp_path, streaming_plant, exe):
    """Counted from when the entry point's handlers are in place: before that (Python
    starting, the console-script wrapper reading the package metadata: 0.2 s here, over a
    second on a loaded machine) a signal has Python's default effect (entry.py)."""
    moments = (0.4, 1.0, 2.5)                # during the imports, just after, while running
    for k, (sig, delay) in enumerate([(s, d) for s in (signal.SIGINT, signal.SIGTERM)
                                      for d in moments]):
        procs = Procs(tmp_path, ros.domain)
        pre = ['-o', str(tmp_path / f'bag{k}')] if exe == 'record' else []
        try:
            p = procs.start(f'{exe}{k}', exe, *pre)
            end = time.monotonic() + 30
            while not _catches_sigterm(p.pid) and p.poll() is None:
                assert time.monotonic() < end, f'{exe}: no signal handler after 30 s'
                time.sleep(0.005)
            time.sleep(delay)
            p.send_signal(sig)
            code = p.wait(60)            # generous: a loaded machine is slow, not wrong
        finally:
            procs.stop_all()
        log = procs.log(f'{exe}{k}')
        assert code == 0, f'{exe} exit {code} after {sig.name} at {delay} s:\n{log[-2000:]}'
        assert 'Traceback' not in log and 'RCLError' not in log, log[-2000:]
    assert streaming_plant.procs['plant'].poll() is None, 'the plant must keep running'


def test_the_plant_exits_0_on_sigint_and_sigterm_and_prints_its_summary(ros, tmp_path):
    for sig in (signal.SIGINT, signal.SIGTERM):
        procs = Procs(tmp_path, ros.domain)
        try:
            p = procs.start('plant', 'plant', '--ros-args', '-p', 'mode:=realtime',
                            '-p', 'wait_for_subscribers:=0',
                            '-p', f'hot_path:={rosutil.HOT_PATH or "python"}')
            # running, not merely started: its loop has begun (on a loaded machine Python's
            # imports alone can take longer than any fixed sleep)
            end = time.monotonic() + 60
            while 'starting: ' not in procs.log('plant') and p.poll() is None:
                assert time.monotonic() < end, 'plant: no "starting:" line after 60 s'
                time.sleep(0.02)
            time.sleep(0.3)                  # a few realtime ticks
            p.send_signal(sig)
            code = p.wait(60)            # generous: a loaded machine is slow, not wrong
        finally:
            procs.stop_all()
        log = procs.log('plant')
        assert code == 0 and 'Traceback' not in log, log[-2000:]
        assert 'plant summary: ' in log


def test_ctrl_c_while_controlling_publishes_a_zero_effort_last(ros, tmp_path):
    # lossless outputs: the controller waits (up to 10 s) until its readers acknowledged
    # every command, the stop zero included (otherwise it lingers only 0.2 s)
    rig = Rig(ros, tmp_path, 'lossless_outputs:=true')
    try:
        rig.send_reference()
        tau = rig.state(dq=(0.3, 0.2, 0.1))
        assert np.any(tau != 0.0)
        n = len(rig.cmds)
        rig.procs.procs['controller'].send_signal(signal.SIGINT)
        assert rig.procs.wait('controller', 20) == 0
        spin_until(ros.executor, lambda: len(rig.cmds) > n, 30, 'the last command')
        assert list(rig.cmds[-1].data) == [0.0, 0.0, 0.0]
    finally:
        rig.procs.stop_all()


# -- lifecycle ------------------------------------------------------------------------------
TARGET = {'configure': 'inactive', 'activate': 'active', 'deactivate': 'inactive',
          'cleanup': 'unconfigured', 'shutdown': 'finalized'}


def _lifecycle(rig, transition=None):
    """The controller's lifecycle state, after ``transition`` if given.

    ChangeState is not idempotent (sent again it is refused from the new state), so it goes
    out once; if its reply is lost (the DDS race right after discovery that call_service
    works around by resending), GetState tells whether the node reached the target."""
    ros = rig.ros
    g = ros.node.create_client(GetState, '/ibnlf_controller/get_state')

    def state():
        return call_service(ros.executor, g, GetState.Request()).current_state.label
    if transition is not None:
        c = ros.node.create_client(ChangeState, '/ibnlf_controller/change_state')
        spin_until(ros.executor, c.service_is_ready, 30, 'change_state')
        fut = c.call_async(ChangeState.Request(transition=Transition(label=transition)))
        reply_by, end = time.monotonic() + 6.0, time.monotonic() + 30.0
        spin_until(ros.executor, lambda: fut.done() or time.monotonic() > reply_by, 30,
                   'the reply')
        while not fut.done():
            # no reply within 6 s: judge by the state (the node answers GetState meanwhile)
            if state() == TARGET[transition]:
                break
            assert time.monotonic() < end, f'{transition}: no reply and not {TARGET[transition]}'
            _spin(ros, 0.5)
        if fut.done():
            assert fut.result().success, transition
        else:
            c.remove_pending_request(fut)
    return state()


def _states_without_answer(rig, n=5):
    before = len(rig.cmds)
    for _ in range(n):
        rig.t_ns += 1_000_000
        m = rig_state_msg(rig.t_ns)
        rig.state_pub.publish(m)
    _spin(rig.ros, 0.5)
    return rig.cmds[before:]


def rig_state_msg(t_ns):
    from sensor_msgs.msg import JointState

    from ibnlf_ros.nodes.conversions import ns_to_time
    m = JointState()
    m.header.stamp = ns_to_time(t_ns)
    m.name = list(JOINTS)
    m.position = [float(v) for v in Q0]
    m.velocity = [0.1, 0.1, 0.1]
    return m


def test_deactivate_publishes_one_zero_effort_then_nothing_and_activate_resumes(ros, tmp_path):
    rig = Rig(ros, tmp_path)
    try:
        assert _lifecycle(rig) == 'active'        # autostart: controls at once
        rig.send_reference()
        assert np.any(rig.state(dq=(0.3, 0.2, 0.1)) != 0.0)
        n = len(rig.cmds)
        assert _lifecycle(rig, 'deactivate') == 'inactive'
        spin_until(ros.executor, lambda: len(rig.cmds) > n, 5, 'the zero effort')
        _spin(ros, 0.3)
        assert [list(c.data) for c in rig.cmds[n:]] == [[0.0, 0.0, 0.0]]
        assert _states_without_answer(rig) == []  # inactive: nothing at all
        assert _lifecycle(rig, 'activate') == 'active'
        assert np.all(np.isfinite(rig.state()))   # answers again
        assert _lifecycle(rig, 'deactivate') == 'inactive'
        assert _lifecycle(rig, 'cleanup') == 'unconfigured'
        assert _lifecycle(rig, 'configure') == 'inactive'
        assert _lifecycle(rig, 'activate') == 'active'
        rig.send_reference()
        assert np.all(np.isfinite(rig.state()))
    finally:
        rig.procs.stop_all()


@pytest.mark.parametrize('transition', [
    Transition(id=Transition.TRANSITION_CONFIGURE),        # not from 'active'
    Transition(id=Transition.TRANSITION_CLEANUP),
    Transition(id=99),                                      # no such transition
    Transition(label='bogus'),
])
def test_an_invalid_lifecycle_transition_is_refused_and_the_node_goes_on(rig, transition):
    """Found by a hostile test: rclpy raises inside ~/change_state for a transition id not
    registered from the current state, which killed the node."""
    c = rig.ros.node.create_client(ChangeState, '/ibnlf_controller/change_state')
    res = call_service(rig.ros.executor, c, ChangeState.Request(transition=transition))
    assert res.success is False
    assert _lifecycle(rig) == 'active'
    rig.send_reference()
    assert np.all(np.isfinite(rig.state()))
    assert rig.procs.procs['controller'].poll() is None


def test_autostart_false_waits_unconfigured_and_publishes_nothing(ros, tmp_path):
    rig = Rig(ros, tmp_path, 'autostart:=false')
    try:
        assert _lifecycle(rig) == 'unconfigured'
        assert _states_without_answer(rig) == []
        assert _lifecycle(rig, 'configure') == 'inactive'
        assert _states_without_answer(rig) == []
        assert _lifecycle(rig, 'activate') == 'active'
        rig.send_reference()
        assert np.all(np.isfinite(rig.state()))
    finally:
        rig.procs.stop_all()


# -- clocks, stamps, and what is judged together ----------------------------------------------
def test_stale_state_fires_on_the_steady_clock_even_with_sim_time_and_no_clock(ros, tmp_path):
    """With use_sim_time and no /clock, the ROS clock stands still: the old check never
    fired. Nothing publishes /clock in this test."""
    rig = Rig(ros, tmp_path, 'use_sim_time:=true', 'state_timeout:=0.2')
    try:
        rig.send_reference()
        rig.state()
        n = len(rig.cmds)
        spin_until(ros.executor, lambda: len(rig.cmds) > n, 30, 'the stale fault command')
        assert list(rig.cmds[-1].data) == [0.0, 0.0, 0.0]
        assert rig.cmds[-1].layout.dim[0].label == 'fault'
        spin_until(ros.executor, lambda: any('stale state' in m for m in rig.diag_messages()),
                   30, 'the stale-state diagnostic')
    finally:
        rig.procs.stop_all()


def test_a_far_future_stamp_never_disables_adaptation(rig):
    rig.send_reference()
    rig.state(dq=(0.3, 0.2, 0.1))
    rig.state(dq=(0.3, 0.2, 0.1), dt_ns=10**12)            # 1000 s ahead: resync
    rig.t_ns -= 10**12                                     # the stream goes on as before
    rig.state(dq=(0.3, 0.2, 0.1))                           # 1000 s back: resync
    a = rig.state(dq=(0.3, 0.2, 0.1))
    b = rig.state(dq=(0.3, 0.2, 0.1))
    assert not np.allclose(a, b, rtol=0, atol=1e-12), 'adaptation must move the command'
    spin_until(rig.ros.executor, lambda: any('re-synchronised' in m
                                             for m in rig.diag_messages()), 5,
               'the re-synchronisation to be reported')


def test_a_reference_is_judged_against_a_kc_set_before_the_first_state(rig):
    res = rig.call(rig.set_atomic, SetParametersAtomically.Request(parameters=[
        _dparam('kc', [0.25, 0.85, 1.3])]))
    assert res.result.successful, res.result.reason     # no state, no reference yet
    x = np.array([[0.2, 0.9, 0.8]])                      # inside the old kc, not the new
    from ibnlf_ros.nodes.conversions import trajectory_to_msg
    rig.ref_pub.publish(trajectory_to_msg(0, np.array([0.0]), x, 0 * x, 0 * x))
    spin_until(rig.ros.executor, lambda: any('reference refused' in m and '0.85' in m
                                             for m in rig.diag_messages()), 10,
               'the reference to be refused against the new kc')


def test_a_reference_waiting_for_its_first_sample_blocks_a_contradicting_kc(rig):
    rig.send_reference((0.2, 0.9, 0.8))                  # accepted, not yet in force
    res = rig.call(rig.set_atomic, SetParametersAtomically.Request(parameters=[
        _dparam('kc', [0.25, 0.85, 1.3])]))
    assert not res.result.successful
    assert 'active reference' in res.result.reason


def test_parameters_in_effect_are_stamped_with_the_first_sample_that_used_them(rig):
    events = []
    qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
    rig.ros.node.create_subscription(ParameterEvent, '/ibnlf_controller/parameters_in_effect',
                                     events.append, qos)
    rig.send_reference()
    freeze(rig)
    rig.state()
    first = rig.t_ns
    spin_until(rig.ros.executor, lambda: len(events) >= 1, 10, 'the initial set')
    res = rig.call(rig.set_atomic, SetParametersAtomically.Request(parameters=[
        _dparam('kw', [300.0, 30.0, 30.0])]))
    assert res.result.successful
    rig.state()
    spin_until(rig.ros.executor, lambda: len(events) >= 2, 10, 'the changed set')
    assert [stamp_ns(e.stamp) for e in events] == [first, rig.t_ns]
    full = {p.name: p for p in events[1].changed_parameters}
    assert 'kc' in full and 'nn.nodes' in full                 # the full set every time
    assert list(full['kw'].value.double_array_value) == [300.0, 30.0, 30.0]
    assert events[1].node == '/ibnlf_controller'
    assert all(command_stamp(c) is not None for c in rig.cmds)
    assert re.match(r'stamp=\d+', rig.cmds[-1].layout.dim[0].label)


# -- a bad start-up file --------------------------------------------------------------------
@pytest.mark.parametrize('exe,section,body,field', [
    ('controller', 'ibnlf_controller', 'kc: [0.25, 1.3]', 'kc'),
    ('controller', 'ibnlf_controller', "fault_action: 'brake'", 'fault_action'),
    ('controller', 'ibnlf_controller', 'kz: [4, 4.5, 4]', 'kz'),        # rcl cannot read it
    ('controller', 'ibnlf_controller', "joints: ['a', 'a', 'b']", 'joints'),
    ('plant', 'plant', 'dt: -0.001', 'dt'),
    ('reference', 'reference', "type: 'spiral'", 'type'),
])
def test_a_bad_start_up_file_ends_the_node_with_status_2_and_one_line(
        ros, tmp_path, exe, section, body, field):
    f = tmp_path / 'bad.yaml'
    f.write_text(f'{section}:\n  ros__parameters:\n    {body}\n')
    procs = Procs(tmp_path, ros.domain)
    try:
        p = procs.start(exe, exe, '--ros-args', '--params-file', str(f))
        code = p.wait(60)
    finally:
        procs.stop_all()
    lines = [ln for ln in procs.log(exe).splitlines() if ln.strip()]
    assert code == 2, lines
    assert 'Traceback' not in procs.log(exe)
    errors = [ln for ln in lines if field in ln]
    assert len(errors) == 1 and errors[0] == lines[-1], lines
