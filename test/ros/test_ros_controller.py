"""The controller node over DDS: one command per JointState, joints by name, live parameters,
services, and what it does with bad input (docs/topics.md, docs/safety.md)."""

import numpy as np
import pytest
import rosutil
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters, SetParametersAtomically
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rosutil import Procs, call_service, spin_until
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import SetBool, Trigger
from trajectory_msgs.msg import MultiDOFJointTrajectory

from ibnlf_ros.core.controller import IblfController
from ibnlf_ros.core.kinematics import RRPKinematics
from ibnlf_ros.nodes.conversions import command_stamp, ns_to_time, trajectory_to_msg
from ibnlf_ros.params.controller import controller_params_from

pytestmark = [pytest.mark.ros, pytest.mark.usefixtures("hot_path")]
KIN = RRPKinematics()
Q0 = KIN.ik(np.array([0.21, 0.64, 0.84]))
JOINTS = ['joint1', 'joint2', 'joint3']
REF_QOS = QoSProfile(depth=64, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)


class Rig:
    """The controller as a process, and a test node that plays the robot."""

    def __init__(self, ros, tmp_path, *params):
        self.ros = ros
        self.procs = Procs(tmp_path, ros.domain)
        # no stale fault unless a test asks for one (a later -p state_timeout wins): a
        # stall of the loaded test between two states must not add a zero to exact lists
        args = ['--ros-args', '-p', 'effort_limit:=[1000.0, 1000.0, 1000.0]',
                '-p', 'state_timeout:=600.0']
        for p in params:
            args += ['-p', p]
        self.procs.start('controller', 'controller', *args)
        n = ros.node
        self.cmds, self.diags = [], []
        self.state_pub = n.create_publisher(JointState, '/joint_states', 10)
        self.ref_pub = n.create_publisher(MultiDOFJointTrajectory, '/ibnlf_controller/reference',
                                          REF_QOS)
        n.create_subscription(Float64MultiArray, '/effort_controller/commands',
                              self.cmds.append, 100)
        n.create_subscription(DiagnosticArray, '/diagnostics', self.diags.append, 100)
        self.set_atomic = n.create_client(SetParametersAtomically,
                                          '/ibnlf_controller/set_parameters_atomically')
        self.set_params = n.create_client(SetParameters, '/ibnlf_controller/set_parameters')
        spin_until(ros.executor, lambda: self.set_atomic.service_is_ready() and
                   self.state_pub.get_subscription_count() > 0 and
                   self.ref_pub.get_subscription_count() > 0, 30, 'the controller')
        self.t_ns = 0

    def send_reference(self, x=(0.2, 0.9, 0.8)):
        x = np.array([x])
        self.ref_pub.publish(trajectory_to_msg(0, np.array([0.0]), x, 0 * x, 0 * x))
        spin_until(self.ros.executor, lambda: any(
            'reference accepted' in s.message for d in self.diags for s in d.status), 30,
            'the reference to be accepted')

    def state(self, q=Q0, dq=(0.0, 0.0, 0.0), names=JOINTS, dt_ns=1_000_000, **fields):
        self.t_ns += dt_ns
        m = JointState()
        m.header.stamp = ns_to_time(self.t_ns)
        m.name = list(names)
        order = [JOINTS.index(n) if n in JOINTS else 0 for n in names]
        m.position = fields.get('position', [float(q[i]) for i in order])
        m.velocity = fields.get('velocity', [float(dq[i]) for i in order])
        n0 = len(self.cmds)
        self.state_pub.publish(m)
        t = self.t_ns
        mine = lambda: [c for c in self.cmds[n0:] if command_stamp(c) == t]  # noqa: E731
        spin_until(self.ros.executor, lambda: len(mine()) > 0, 30, 'the answering command')
        answers = mine()
        assert len(answers) == 1, 'exactly one command per state'
        return np.array(answers[0].data)

    def call(self, client, request):
        return call_service(self.ros.executor, client, request)

    def diag_messages(self, level=None):
        return [s.message for d in self.diags for s in d.status
                if s.name.startswith('ibnlf_controller') and (level is None or s.level == level)]


@pytest.fixture
def rig(ros, tmp_path):
    r = Rig(ros, tmp_path)
    yield r
    r.procs.stop_all()


def _dparam(name, values):
    return Parameter(name=name, value=ParameterValue(type=ParameterType.PARAMETER_DOUBLE_ARRAY,
                                                     double_array_value=list(values)))


def test_one_command_per_state_in_joint_order_matched_by_name(rig):
    rig.send_reference()
    tau = rig.state(dq=(0.1, -0.2, 0.05))
    # the same law, offline, on the same sample
    core = IblfController(controller_params_from({'effort_limit': [1000.0] * 3}))
    ref, _ = core.step(Q0, [0.1, -0.2, 0.05], [0.2, 0.9, 0.8], [0] * 3, [0] * 3, 0.0)
    assert tau.shape == (3,) and np.allclose(tau, ref, rtol=1e-9)
    # shuffled names, with an extra joint: mapped by name, same command order
    tau2 = rig.state(dq=(0.1, -0.2, 0.05), names=['joint3', 'gripper', 'joint1', 'joint2'],
                     position=[Q0[2], 9.0, Q0[0], Q0[1]], velocity=[0.05, 0.0, 0.1, -0.2])
    ref2, _ = core.step(Q0, [0.1, -0.2, 0.05], [0.2, 0.9, 0.8], [0] * 3, [0] * 3, 0.001)
    assert np.allclose(tau2, ref2, rtol=1e-9)
    n = len(rig.cmds)
    for _ in range(5):
        rig.state()
    assert len(rig.cmds) == n + 5


def freeze(rig, on=True):
    client = rig.ros.node.create_client(SetBool, '/ibnlf_controller/freeze_adaptation')
    assert rig.call(client, SetBool.Request(data=on)).success


def test_live_atomic_gain_change_changes_the_next_command(rig):
    rig.send_reference()
    freeze(rig)                    # so that only the gains can change the command
    before = rig.state(dq=(0.3, 0.2, 0.1))
    assert np.allclose(rig.state(dq=(0.3, 0.2, 0.1)), before, rtol=1e-12)
    res = rig.call(rig.set_atomic, SetParametersAtomically.Request(parameters=[
        _dparam('kw', [300.0, 30.0, 30.0]), _dparam('kz', [6.0, 6.0, 6.0])]))
    assert res.result.successful, res.result.reason
    after = rig.state(dq=(0.3, 0.2, 0.1))
    assert np.max(np.abs(after - before)) > 1.0


@pytest.mark.parametrize('params,reason', [
    ([_dparam('kz', [5.0, -1.0, 5.0])], 'kz: expected every value > 0'),
    ([_dparam('kw', [1.0, 2.0])], 'kw: expected length 3, got length 2'),
    ([_dparam('gamma', [1.0, float('nan'), 1.0])], 'gamma: expected finite numbers'),
    ([_dparam('kc', [0.1, 1.3, 1.3])], 'kc: [0.1, 1.3, 1.3] is violated by the current state'),
    ([_dparam('kc', [0.25, 0.85, 1.3])], 'violated by the active reference'),
    ([_dparam('kw', [1.0, 1.0, 1.0]), _dparam('delta', [0.0, 0.1, 0.1])],
     'delta: expected every value > 0'),
])
def test_invalid_sets_are_rejected_whole_with_the_reason(rig, params, reason):
    rig.send_reference()
    rig.state()
    freeze(rig)
    before = rig.state(dq=(0.3, 0.2, 0.1))
    res = rig.call(rig.set_atomic, SetParametersAtomically.Request(parameters=params))
    assert not res.result.successful
    assert reason in res.result.reason
    # the old values stay in effect (the first parameter of a bad pair did not land either)
    after = rig.state(dq=(0.3, 0.2, 0.1))
    assert np.allclose(after, before, rtol=1e-12)


def test_a_parameter_of_the_wrong_type_is_refused_with_the_old_values_kept(rig):
    rig.send_reference()
    freeze(rig)
    before = rig.state(dq=(0.3, 0.2, 0.1))
    wrong = Parameter(name='kz', value=ParameterValue(type=ParameterType.PARAMETER_STRING,
                                                      string_value='fast'))
    res = rig.call(rig.set_atomic, SetParametersAtomically.Request(
        parameters=[_dparam('kw', [300.0, 30.0, 30.0]), wrong]))
    assert not res.result.successful and 'type' in res.result.reason.lower()
    assert np.array_equal(rig.state(dq=(0.3, 0.2, 0.1)), before)


def test_read_only_parameter_is_refused(rig):
    res = rig.call(rig.set_params, SetParameters.Request(parameters=[Parameter(
        name='nn.nodes', value=ParameterValue(type=ParameterType.PARAMETER_INTEGER,
                                              integer_value=8))]))
    assert not res.results[0].successful
    assert 'read-only' in res.results[0].reason


def test_reset_and_freeze_services(rig):
    rig.send_reference()
    for _ in range(20):
        rig.state(dq=(0.3, 0.2, 0.1))
    reset = rig.ros.node.create_client(Trigger, '/ibnlf_controller/reset_adaptation')
    freeze(rig)
    a = rig.state(dq=(0.3, 0.2, 0.1))
    b = rig.state(dq=(0.3, 0.2, 0.1))
    assert np.allclose(a, b, rtol=1e-12)        # frozen: same sample, same command
    freeze(rig, False)
    c = rig.state(dq=(0.3, 0.2, 0.1))
    d = rig.state(dq=(0.3, 0.2, 0.1))
    assert not np.allclose(c, d, rtol=1e-12)    # learning again
    r = rig.call(reset, Trigger.Request())
    assert r.success and 'reset' in r.message
    e = rig.state(dq=(0.3, 0.2, 0.1))
    fresh = IblfController(controller_params_from({'effort_limit': [1000.0] * 3}))
    ref, _ = fresh.step(Q0, [0.3, 0.2, 0.1], [0.2, 0.9, 0.8], [0] * 3, [0] * 3, 0.0)
    assert np.allclose(e, ref, rtol=1e-9)


def test_bad_joint_states_get_the_fault_action_and_the_node_recovers(rig):
    rig.send_reference()
    good = rig.state()
    cases = [dict(names=['joint1', 'joint2']),                               # missing joint
             dict(position=[0.0, 1.0]),                                     # wrong length
             dict(position=[float('nan'), 1.0, 1.0]),                       # NaN
             dict(velocity=[0.0, float('inf'), 0.0])]                       # inf
    for case in cases:
        tau = rig.state(**case)
        assert np.all(tau == 0.0), case                                     # zero effort
    spin_until(rig.ros.executor, lambda: any(
        'bad JointState skipped' in m for m in rig.diag_messages(DiagnosticStatus.ERROR)),
        5, 'an ERROR diagnostic naming the bad JointState')
    errors = ' '.join(rig.diag_messages(DiagnosticStatus.ERROR))
    assert 'JointState lacks joints' in errors or 'not finite' in errors or 'lengths' in errors
    assert np.all(np.isfinite(rig.state()))
    back = rig.state()
    assert np.all(np.isfinite(back)) and np.any(back != 0.0) and good.shape == back.shape


@pytest.mark.parametrize('names, want', [
    (['a', 'b', 'c'], "JointState lacks joints ['joint1', 'joint2', 'joint3']: got names "
                      "['a', 'b', 'c'], expected ['joint1', 'joint2', 'joint3']"),
    (['joint1', 'joint1', 'joint3'], "JointState names joints ['joint1'] more than once: got "
                                     "names ['joint1', 'joint1', 'joint3'], expected each "
                                     "name once"),
    ([], "JointState lacks joints ['joint1', 'joint2', 'joint3']: got names [], expected")])
def test_a_joint_state_refused_for_its_names_names_them(rig, names, want):
    """The python path's text on both paths: the names received, not only their count (a
    review found the compiled path saying "got 3 names")."""
    rig.send_reference()
    rig.state()
    n = len(names)
    tau = rig.state(names=names, position=[0.1] * n, velocity=[0.0] * n)
    assert np.all(tau == 0.0)
    spin_until(rig.ros.executor, lambda: any(
        want in m for m in rig.diag_messages(DiagnosticStatus.ERROR)),
        5, f'an ERROR diagnostic saying {want!r}')


@pytest.mark.parametrize('position', [1e7, 1e300])
def test_an_implausible_state_is_refused_naming_the_input_and_its_values(rig, position):
    """A finite joint position beyond +-1e6: the fault action, and the python path's text
    on both paths (a review found the compiled path saying "no reference yet")."""
    rig.send_reference()
    rig.state()
    tau = rig.state(position=[0.1, 1.2, position])
    assert np.all(tau == 0.0)
    want = f'control step refused: q must be within +-1e+06, got [[0.1, 1.2, {position!r}]]'
    spin_until(rig.ros.executor, lambda: any(
        want in m for m in rig.diag_messages(DiagnosticStatus.ERROR)),
        5, f'an ERROR diagnostic saying {want!r}')
    assert not any('no reference' in m for m in rig.diag_messages(DiagnosticStatus.ERROR))
    assert np.all(np.isfinite(rig.state())) and np.any(rig.state() != 0.0)


@pytest.mark.parametrize('law', ['blf', 'nn'])
def test_the_law_parameter_runs_a_baseline_through_the_node(ros, tmp_path, law):
    """law:=blf / nn: the node answers with that law's command (the same law offline), not
    the iBLF's; read-only like the NN layout."""
    from ibnlf_ros.core.baselines import make_law
    rig = Rig(ros, tmp_path, f'law:={law}')
    try:
        if rosutil.HOT_PATH == 'compiled':
            # the compiled path runs the iBLF only: configure fails, naming why
            want = f"the compiled hot path runs law iblf only, got law '{law}'"
            spin_until(ros.executor, lambda: want in rig.procs.log('controller'), 30,
                       'configure to fail naming the law')
            assert 'configure failed: hot_path compiled cannot run here' in \
                rig.procs.log('controller')
            return
        rig.send_reference()
        tau = rig.state(dq=(0.1, -0.2, 0.05))
        params = controller_params_from({'effort_limit': [1000.0] * 3})
        ref, _ = make_law(law, params).step(Q0, [0.1, -0.2, 0.05], [0.2, 0.9, 0.8], [0] * 3,
                                             [0] * 3, 0.0)
        iblf, _ = IblfController(params).step(Q0, [0.1, -0.2, 0.05], [0.2, 0.9, 0.8],
                                              [0] * 3, [0] * 3, 0.0)
        assert np.allclose(tau, ref, rtol=1e-9) and not np.allclose(tau, iblf, rtol=1e-3)
        p = Parameter(name='law', value=ParameterValue(type=ParameterType.PARAMETER_STRING,
                                                       string_value='iblf'))
        res = rig.call(rig.set_params, SetParameters.Request(parameters=[p]))
        assert not res.results[0].successful and 'read-only' in res.results[0].reason
    finally:
        rig.procs.stop_all()


def test_raw_intake_takes_a_long_reference_and_refuses_malformed_bytes(rig):
    """~/reference is taken serialized and decoded with numpy (nodes/cdr.py): a 3,001-point
    reference is accepted and in force; bytes that are no trajectory (truncated, or a point
    count beyond the message) are refused with the byte and the reason on /diagnostics, and
    the previous reference stays in force."""
    from rclpy.serialization import serialize_message
    rig.send_reference()
    freeze(rig)
    at_setpoint = rig.state()
    t = np.arange(3001) * 0.01
    x = np.tile([0.2, 0.6, 0.8], (3001, 1))        # held at another point for 30 s
    data = serialize_message(trajectory_to_msg(0, t, x, 0 * x, 0 * x))
    rig.ref_pub.publish(data)                      # the bytes, as a recorder would replay them
    spin_until(rig.ros.executor, lambda: any(
        'reference accepted: 3001 points over 30 s' in m for m in rig.diag_messages()), 30,
        'the 3,001-point reference to be accepted')
    held = rig.state()
    assert not np.allclose(held, at_setpoint, rtol=1e-6)
    huge_count = data[:48] + (2**32 - 1).to_bytes(4, 'little') + data[52:]  # K at 48
    for bad, reason in ((data[:len(data) // 2], 'points[1500].'),
                        (huge_count, 'points declares 4294967295 elements')):
        rig.ref_pub.publish(bad)
        spin_until(rig.ros.executor, lambda r=reason: any(
            'malformed CDR at byte' in m and r in m and 'previous one kept' in m
            for m in rig.diag_messages(DiagnosticStatus.WARN)), 30, f'the refusal ({reason})')
        assert np.array_equal(rig.state(), held)


def test_two_different_refusals_back_to_back_both_reach_the_log(rig):
    """Every WARN goes through one call site; rclpy's throttle keys on the call site, so it
    logged the first refusal of a second and dropped the next, whatever it said. Now one
    line per kind of message: bytes that are no trajectory, then a reference outside the
    box, sent back to back, are both in the log."""
    from rclpy.serialization import serialize_message
    rig.send_reference()
    rig.state()
    t = np.arange(3) * 0.5
    x = np.tile([0.2, 0.6, 0.8], (3, 1))
    good = serialize_message(trajectory_to_msg(0, t, x, 0 * x, 0 * x))
    far = np.array([[0.2, 0.6, 50.0]])
    outside = trajectory_to_msg(0, np.array([0.0]), far, 0 * far, 0 * far)
    rig.ref_pub.publish(good[:len(good) // 2])
    rig.ref_pub.publish(outside)
    want = ('reference refused, previous one kept: malformed CDR at byte',
            'reference refused, previous one kept: reference leaves the constraint set')
    spin_until(rig.ros.executor, lambda: all(w in rig.procs.log('controller') for w in want),
               30, f'both refusals in the log: {want}')


@pytest.fixture
def procs(ros, tmp_path):
    p = Procs(tmp_path, ros.domain)
    yield p
    p.stop_all()


def test_a_remapped_command_topic_is_where_the_efforts_go_and_what_the_log_names(ros, procs):
    """``-r /effort_controller/commands:=/arm/commands`` (a ros2_control controller of
    another name): the efforts are published there, on both paths, and the "active" line
    names the remapped topic, not the default one (a review found the default named)."""
    procs.start('controller', 'controller', '--ros-args',
                '-r', '/effort_controller/commands:=/arm/commands',
                '-p', 'effort_limit:=[1000.0, 1000.0, 1000.0]', '-p', 'state_timeout:=600.0')
    n = ros.node
    cmds, default = [], []
    n.create_subscription(Float64MultiArray, '/arm/commands', cmds.append, 100)
    n.create_subscription(Float64MultiArray, '/effort_controller/commands', default.append, 100)
    states = n.create_publisher(JointState, '/joint_states', 10)
    ref = n.create_publisher(MultiDOFJointTrajectory, '/ibnlf_controller/reference', REF_QOS)
    spin_until(ros.executor, lambda: states.get_subscription_count() > 0 and
               ref.get_subscription_count() > 0, 30, 'the controller')
    x = np.array([[0.2, 0.9, 0.8]])
    ref.publish(trajectory_to_msg(0, np.array([0.0]), x, 0 * x, 0 * x))
    k = 0

    def answered():
        nonlocal k
        k += 1
        m = JointState()
        m.header.stamp = ns_to_time(k * 1_000_000)
        m.name = JOINTS
        m.position = [float(v) for v in Q0]
        m.velocity = [0.0, 0.0, 0.0]
        states.publish(m)
        return any(command_stamp(c) is not None for c in cmds)

    spin_until(ros.executor, answered, 30, 'a command on /arm/commands')
    assert default == []
    assert 'active: publishing efforts on /arm/commands' in procs.log('controller')


@pytest.mark.slow
def test_parameter_sets_back_to_back_while_it_controls_never_stop_the_node(rig):
    """Gain sets sent as fast as the controller answers them (up to 20 unanswered), one
    beside every state: every state is answered, the node stays up, and its log has no
    traceback. (With the compiled path the drain iterated the pending sets while the
    executor thread added one: the controller died of 'dictionary changed size during
    iteration' under the blackout benchmark's 1 kHz sets.)"""
    rig.send_reference()
    pending, sets = [], 0
    for k in range(1500):
        pending = [f for f in pending if not f.done()]
        if len(pending) < 20:
            g = 1.0 + 0.1 * (k % 2)
            pending.append(rig.set_atomic.call_async(SetParametersAtomically.Request(
                parameters=[_dparam('kw', [100.0 * g, 10.0 * g, 10.0 * g]),
                            _dparam('kz', [5.0 * g] * 3)])))
            sets += 1
        rig.state()                           # asserts exactly one answer per state
    spin_until(rig.ros.executor, lambda: all(f.done() for f in pending), 30,
               'the last sets to be answered')
    assert rig.procs.procs['controller'].poll() is None, rig.procs.log('controller')[-2000:]
    assert 'Traceback' not in rig.procs.log('controller')
    assert sets > 100
