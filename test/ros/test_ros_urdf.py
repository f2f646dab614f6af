"""Any arm through the ROS nodes: the panda scenario end to end, the URDF from the latched
/robot_description topic, the markers, point targets (issue 13, docs/history.md)."""

import subprocess

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PointStamped
from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rosutil import LIB, Procs, call_service, new_domain, require_install, spin_until
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, String
from trajectory_msgs.msg import MultiDOFJointTrajectory
from visualization_msgs.msg import Marker

from ibnlf_ros.analysis.analyze import load_run
from ibnlf_ros.core.kinematics import read_urdf
from ibnlf_ros.nodes.conversions import command_stamp, ns_to_time, trajectory_to_msg
from ibnlf_ros.offline.simulate import simulate
from ibnlf_ros.params.controller import kinematics_from
from ibnlf_ros.scenario import load_scenario

pytestmark = pytest.mark.ros
PANDA_URDF = 'package://example-robot-data/robots/panda_description/urdf/panda.urdf'
JOINTS = [f'panda_joint{i}' for i in range(1, 8)]
Q_HOME = [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785]
CENTER, KC = [0.484, 0.08, 0.4126], [0.1, 0.18, 0.2]
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)


@pytest.mark.slow
def test_panda_demo_through_the_nodes_reproduces_simulate(tmp_path):
    """`demo --scenario panda` (plant integrating the URDF with ABA, controller with
    Pinocchio's kinematics, 7 joints, a centred box) equals `simulate panda` to 1e-6."""
    require_install()
    env = Procs(tmp_path, new_domain()).env
    out = tmp_path / 'panda'
    r = subprocess.run([str(LIB / 'demo'), '--scenario', 'panda', '--out', str(out),
                        '--duration', '2'], env=env, capture_output=True, text=True,
                       timeout=600, start_new_session=True)
    assert r.returncode == 0, r.stdout + r.stderr
    run = load_run(out / 'bag')
    sim = simulate(load_scenario('panda', 2.0))
    assert run['t'].size == sim['t'].size == 2001
    assert run['tau'].shape == (2001, 7)
    assert np.max(np.abs(run['x'] - sim['x'])) <= 1e-6
    assert np.max(np.abs(run['tau'] - sim['tau'])) <= 1e-6 * np.max(np.abs(sim['tau']))
    assert run['box_center'].tolist() == CENTER


class PandaRig:
    """The controller as a process, robot urdf with the URDF on /robot_description."""

    def __init__(self, ros, tmp_path):
        self.ros = ros
        self.procs = Procs(tmp_path, ros.domain)
        n = ros.node
        self.desc_pub = n.create_publisher(String, '/robot_description', LATCHED)
        self.desc_pub.publish(String(data=read_urdf('', PANDA_URDF)))
        self.procs.start('controller', 'controller', '--ros-args', '-p', 'robot:=urdf',
                         '-p', 'base_frame:=panda_link0', '-p', 'tip_frame:=panda_hand_tcp',
                         '-p', f'joints:=[{", ".join(JOINTS)}]',
                         '-p', f'box_center:={CENTER}', '-p', f'kc:={KC}',
                         '-p', 'state_timeout:=30.0', '-p', 'max_velocity:=0.1',
                         '-p', 'max_acceleration:=0.5')
        self.cmds, self.diags, self.refs = [], [], []
        self.markers = {}
        self.state_pub = n.create_publisher(JointState, '/joint_states', 10)
        self.target_pub = n.create_publisher(PointStamped, '/ibnlf_controller/target', 10)
        self.traj_pub = n.create_publisher(MultiDOFJointTrajectory,
                                           '/ibnlf_controller/reference', LATCHED)
        n.create_subscription(Float64MultiArray, '/effort_controller/commands',
                              self.cmds.append, 100)
        n.create_subscription(DiagnosticArray, '/diagnostics', self.diags.append, 100)
        # x_d of each sample: the values labelled task_reference.x, .y, .z of the state
        n.create_subscription(JointState, '/ibnlf_controller/controller_state',
                              lambda m: self.refs.append(np.array(
                                  [v for k, v in zip(m.name, m.position)
                                   if k.startswith('task_reference.')])), 1000)
        for name in ('constraint_box', 'reference_path'):
            n.create_subscription(Marker, f'/ibnlf_controller/{name}',
                                  lambda m, k=name: self.markers.__setitem__(k, m), LATCHED)
        spin_until(ros.executor, lambda: self.state_pub.get_subscription_count() > 0 and
                   self.target_pub.get_subscription_count() > 0 and
                   'constraint_box' in self.markers, 60, 'the controller and its box')
        self.t_ns = 0
        # the box comes at configure; states are answered once active: until then, states
        # are ignored (counted), so send one a moment until one is answered
        for _ in range(100):
            try:
                self.state(timeout=0.3)
                break
            except AssertionError:
                continue
        else:
            raise AssertionError('the controller never answered a state')

    def state(self, q=Q_HOME, names=JOINTS, dt_ns=1_000_000, timeout=10.0):
        self.t_ns += dt_ns
        m = JointState()
        m.header.stamp = ns_to_time(self.t_ns)
        m.name = list(names)
        m.position = [float(v) for v in q]
        m.velocity = [0.0] * len(q)
        n0 = len(self.cmds)
        self.state_pub.publish(m)
        t = self.t_ns
        mine = lambda: [c for c in self.cmds[n0:] if command_stamp(c) == t]  # noqa: E731
        spin_until(self.ros.executor, lambda: len(mine()) > 0, timeout, 'the answering command')
        return mine()[0]

    def messages(self):
        return [s.message for d in self.diags for s in d.status
                if s.name.startswith('ibnlf_controller')]

    def wait_message(self, text, what):
        spin_until(self.ros.executor, lambda: any(text in m for m in self.messages()), 10, what)


@pytest.fixture
def panda(ros, tmp_path):
    r = PandaRig(ros, tmp_path)
    yield r
    r.procs.stop_all()


def test_urdf_from_the_topic_markers_joints_by_name_and_point_targets(panda):
    box = panda.markers['constraint_box']
    assert box.header.frame_id == 'panda_link0' and box.type == Marker.CUBE
    assert [box.pose.position.x, box.pose.position.y, box.pose.position.z] == CENTER
    assert np.allclose([box.scale.x, box.scale.y, box.scale.z], 2 * np.array(KC))
    # seven efforts per state, in the joints order; the fingers are not joints of the model
    cmd = panda.state()
    assert len(cmd.data) == 7 and np.all(np.isfinite(cmd.data))
    # effort_limit (default empty: the URDF's) is live and sized by the model
    client = panda.ros.node.create_client(SetParameters, '/ibnlf_controller/set_parameters')

    def set_limit(values):
        p = Parameter(name='effort_limit', value=ParameterValue(
            type=ParameterType.PARAMETER_DOUBLE_ARRAY, double_array_value=values))
        return call_service(panda.ros.executor, client,
                            SetParameters.Request(parameters=[p])).results[0]
    bad = set_limit([50.0] * 3)
    assert not bad.successful and 'expected one per joint of the model: 7' in bad.reason
    assert set_limit([80.0] * 4 + [12.0] * 3).successful
    # a target outside the box, or too close to a face, is refused with the reason
    x0 = kinematics_from({'robot': 'urdf', 'robot_description_file': PANDA_URDF,
                          'base_frame': 'panda_link0', 'tip_frame': 'panda_hand_tcp',
                          'joints': JOINTS}).fk(np.array(Q_HOME))
    for point, why in (([0.484, 0.3, 0.41], 'outside the box on axis 2'),
                       ([0.484, 0.255, 0.41], 'closer than target_margin'),
                       ([0.5, 0.05, 0.45, 'map'], "frame_id 'map' is not base_frame")):
        m = PointStamped()
        m.header.frame_id = point[3] if len(point) > 3 else 'panda_link0'
        m.point.x, m.point.y, m.point.z = point[:3]
        panda.target_pub.publish(m)
        panda.wait_message(why, f'the refusal ({why})')
    # a target inside: a smooth, velocity-limited move from the current reference to it
    goal = np.array([0.5, 0.05, 0.45])
    m = PointStamped()
    m.header.frame_id = 'panda_link0'
    m.point.x, m.point.y, m.point.z = goal.tolist()
    panda.target_pub.publish(m)
    panda.wait_message('target accepted', 'the target')
    spin_until(panda.ros.executor, lambda: 'reference_path' in panda.markers, 10, 'the path')
    path = panda.markers['reference_path']
    assert path.type == Marker.LINE_STRIP and path.header.frame_id == 'panda_link0'
    assert np.allclose([path.points[-1].x, path.points[-1].y, path.points[-1].z], goal)
    assert np.allclose([path.points[0].x, path.points[0].y, path.points[0].z], x0, atol=1e-9)
    n0 = len(panda.refs)
    for _ in range(40):                               # 2 s in steps of 50 ms
        panda.state(dt_ns=50_000_000)
    spin_until(panda.ros.executor, lambda: len(panda.refs) >= n0 + 40, 10, 'the references')
    xs = np.array(panda.refs[n0:n0 + 40])
    steps = np.linalg.norm(np.diff(np.vstack([x0, xs]), axis=0), axis=1)
    assert np.all(steps <= 0.1 * 0.05 + 1e-9)         # never faster than max_velocity
    assert np.allclose(xs[-1], goal, atol=1e-9)        # at rest at the goal
    # the newest input wins: a trajectory message replaces the move
    x = np.array([[0.48, 0.1, 0.42]])
    panda.traj_pub.publish(trajectory_to_msg(0, np.array([0.0]), x, 0 * x, 0 * x))

    def replaced():
        panda.state()
        last = panda.refs[-1] if panda.refs else None
        return last is not None and np.allclose(last, x[0])
    spin_until(panda.ros.executor, replaced, 10, 'the trajectory to replace the move')
    # a JointState of the wrong joint set is a fault: zero effort
    bad = panda.state(q=[0.0, 0.1, 0.2], names=['joint1', 'joint2', 'joint3'])
    assert list(bad.data) == [0.0] * 7
    panda.wait_message('bad JointState skipped', 'the fault')
