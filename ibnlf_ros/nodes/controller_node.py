"""The iBLF-NN controller node ``ibnlf_controller`` (docs/topics.md): a thin, managed adapter.

It converts messages to arrays, calls ``IblfController.step`` once per JointState with dt
from the header stamps, and converts back. The control arithmetic lives in the core, the
safety decisions (docs/safety.md) in ``core.supervisor``.

Threads (see ``hotpath``): the control sample runs in the main thread, served directly from
/joint_states; parameters, references, services, lifecycle transitions and diagnostics run
in the executor's thread. The two meet only in a hand-off: the executor thread parses and
validates in full, then leaves an immutable result (parameters, a trajectory, a request) in
an inbox, which the next sample picks up. A short lock guards only those O(1) hand-offs and
the publishing of a command (so that a deactivation's zero effort is really the last), so
no validation ever holds up a sample.

Lifecycle (``rclpy.lifecycle``): unconfigured -> configure -> inactive -> activate -> active.
Only an active controller publishes commands; deactivation publishes one zero effort and
then nothing. ``autostart`` (default true) configures and activates at start-up, so
``ros2 run ibnlf_ros controller`` controls at once.
"""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Point, PointStamped, Vector3Stamped
from rcl_interfaces.msg import ParameterEvent
from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration
from rclpy.event_handler import PublisherEventCallbacks
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, String
from std_srvs.srv import SetBool, Trigger
from trajectory_msgs.msg import MultiDOFJointTrajectory
from visualization_msgs.msg import Marker

from ..core.baselines import make_law
from ..core.controller import IblfController
from ..core.errors import ReferenceError_
from ..core.reference import PointTrajectory, ReferenceManager, point_to_point
from ..core.supervisor import ERROR, OK, WARN, Event, LogThrottle, Supervisor, SupervisorSettings
from ..core.weights import load_into, read_weights, snapshot, write_weights
from ..params.controller import (
    CONTROLLER_NODE,
    CONTROLLER_SCHEMA,
    controller_params_from,
    joint_names_from,
    kinematics_from,
    weights_identity,
)
from ..params.ros import declare_schema, install_validator, read_schema
from ..state_layout import STATE_LABELS, STATE_TOPIC, STATE_TOPICS, StateEncoder
from .cdr import trajectory_from_cdr
from .compiled import DRAIN_PERIOD, CompiledPath
from .compiled import choose as choose_hot_path
from .conversions import (
    MessageError,
    command_msg,
    joint_state_arrays,
    stamp_ns,
)
from .hotpath import HIGH_RATE_DEPTH, LOSSLESS_QOS, DirectLoop, StartupError, run_node
from .rt import HotPathUnavailable
from .sched import apply_realtime_priority

__all__ = ['ControllerNode', 'main', 'REFERENCE_QOS', 'STATE_TOPIC', 'STATE_TOPICS',
           'STATE_LABELS', 'state_values', 'PARAMETERS_QOS', 'LATCHED_QOS', 'PATH_POINTS',
           'default_weights_path']

REFERENCE_QOS = QoSProfile(depth=64, reliability=ReliabilityPolicy.RELIABLE,
                           durability=DurabilityPolicy.TRANSIENT_LOCAL)
# ~/parameters_in_effect: every parameter set in force, latched with its history
PARAMETERS_QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                            durability=DurabilityPolicy.TRANSIENT_LOCAL)
# what robot_state_publisher publishes /robot_description with, and the markers
LATCHED_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
PATH_POINTS = 500          # ~/reference_path: at most this many points a trajectory
# the diagnostics fields of ~/controller_state, in the order of its labels (STATE_LABELS);
# x_ref is the reference sampled, the others are row 0 of StepDiagnostics
_STATE_FIELDS = tuple(STATE_TOPICS.values())
_S = TransitionCallbackReturn


def state_values(d, xd) -> np.ndarray:
    """The (24,) values of one sample in the order of STATE_LABELS: x_ref is ``xd``, the
    rest row 0 of StepDiagnostics ``d``."""
    return np.concatenate([xd if f == 'x_ref' else getattr(d, f)[0]
                           for f in _STATE_FIELDS]).astype(np.float64, copy=False)


def default_weights_path(node_name: str) -> Path:
    """Where ~/save_weights writes when weights_file is empty:
    $ROS_HOME/ibnlf_ros/<node>.weights.npz ($ROS_HOME defaults to ~/.ros), the node's fully
    qualified name with its slashes as dots (/arm/ibnlf_controller: arm.ibnlf_controller)."""
    home = Path(os.environ.get('ROS_HOME') or Path.home() / '.ros').expanduser()
    return home / 'ibnlf_ros' / f'{node_name.strip("/").replace("/", ".")}.weights.npz'


def _peak(a, b):
    if a is None:
        return b
    return a if b is None else np.maximum(a, b)


class _Inbox:
    """What the executor thread hands to the next sample; every field is replaced whole."""

    def __init__(self) -> None:
        self.params = None              # (values, ControllerParams, ParameterEvent)
        self.references: list = []      # [(start_ns | None, PointTrajectory, peak)]
        self.reset = False
        self.freeze: bool | None = None


class ControllerNode(LifecycleNode):
    def __init__(self, executor, **kwargs) -> None:
        super().__init__(CONTROLLER_NODE, **kwargs)
        # robot urdf without robot_description(_file): the URDF comes on /robot_description
        self.kinematics = None
        try:
            declare_schema(self, CONTROLLER_SCHEMA)
            values = read_schema(self, CONTROLLER_SCHEMA)
            self._wait_description = values['robot'] == 'urdf' and not (
                values['robot_description'].strip() or values['robot_description_file'])
            params = None
            if not self._wait_description:
                self.kinematics = kinematics_from(values)
                params = controller_params_from(values, self.kinematics)
        except Exception as exc:       # noqa: BLE001 - any bad start-up value: one line
            raise StartupError(f'ibnlf_controller: invalid parameters: {exc}') from None
        self.values = values
        self.joints = self._joint_names(values)
        self.params = params                     # in force (the core's, once configured)
        self.frame_id = values['base_frame'] if values['robot'] == 'urdf' else 'world'
        self._autostart_pending = False
        self._ref_now = None                     # (x_d, dx_d, ddx_d) of the latest sample
        self.core: IblfController | None = None
        self.sup = Supervisor(self._settings(values))
        self.refs = ReferenceManager()
        self.loop = DirectLoop(self, executor)
        self._inbox = _Inbox()
        self._handoff = threading.Lock()         # O(1) hand-offs and command publishing
        # held by the sample while the core's adaptive state changes, and by ~/save_weights
        # while it copies W and p_hat (a copy: the file is written after, in the executor)
        self._stepping = threading.Lock()
        self._weights_identity: dict | None = None  # what this core's weights belong to
        self._weights_source = ''                    # the file they started from, if any
        self._active = False
        self._x_last: np.ndarray | None = None  # replaced whole by the sample
        self._ref_peak: np.ndarray | None = None  # max |x_d| of the references in force
        self._inbox_peak: np.ndarray | None = None  # ... and of those waiting in the inbox
        self._pending_event: ParameterEvent | None = None  # published at its first sample
        self._last_cmd = np.zeros(len(self.joints))
        self.samples = 0
        self.ignored_states = 0                  # received while not active
        self._window = (OK, 'running')
        self._last_diag = 0.0
        self._log_throttle = LogThrottle(1.0)

        qos = LOSSLESS_QOS if values['lossless_outputs'] else HIGH_RATE_DEPTH
        # hot_path: compiled runs /joint_states -> step -> command in a C thread (compiled.py)
        self.hot_path, self._hot_path_why = choose_hot_path(values)
        self.rt: CompiledPath | None = None
        self.cmd_pub = None
        if self.hot_path == 'compiled':
            try:
                self.rt = CompiledPath(self, self.joints, bool(values['lossless_outputs']),
                                       HIGH_RATE_DEPTH)
            except HotPathUnavailable as exc:
                self.hot_path, self._hot_path_why = 'error', str(exc)
        elif values['hot_path'] == 'auto':
            self.get_logger().info(f'hot_path auto: python, because {self._hot_path_why}')
        apply_realtime_priority(values['realtime_priority'], self.rt is not None,
                                self.get_logger())
        if self.rt is None:
            self.cmd_pub = self.create_publisher(Float64MultiArray,
                                                 '/effort_controller/commands', qos)
        # the state topics go without the default QoS-event handlers (fewer waitables for the
        # executor); the command topic keeps them: a QoS mismatch there is what users must see
        quiet = PublisherEventCallbacks(use_default_callbacks=False)
        # ~/controller_state: the whole state of a sample in one labelled message
        # (sensor_msgs/JointState: header.stamp, name = labels, position = values)
        self.state_pub = self.create_publisher(JointState, f'~/{STATE_TOPIC}', qos,
                                               event_callbacks=quiet)
        # ... published as bytes, written into copies of one template (StateEncoder)
        self._state_enc = StateEncoder(self.frame_id)
        # the eight older Vector3Stamped topics, one a quantity, if asked for
        self.state_pubs = {}
        if values['state_vector_topics']:
            self.state_pubs = {name: self.create_publisher(Vector3Stamped, f'~/{name}', qos,
                                                           event_callbacks=quiet)
                               for name in STATE_TOPICS}
        self._state_msgs = {name: Vector3Stamped() for name in self.state_pubs}
        for m in self._state_msgs.values():
            m.header.frame_id = self.frame_id
        self.box_pub = self.create_publisher(Marker, '~/constraint_box', LATCHED_QOS)
        self.path_pub = self.create_publisher(Marker, '~/reference_path', LATCHED_QOS)
        self.params_pub = self.create_publisher(ParameterEvent, '~/parameters_in_effect',
                                                PARAMETERS_QOS)
        self.diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)

        install_validator(self, CONTROLLER_SCHEMA, extra=self._state_checks)
        self.add_post_set_parameters_callback(self._on_params_set)
        if self.rt is None:
            self.loop.subscribe(JointState, '/joint_states', self._on_state, 10)
        # raw: the bytes, decoded with numpy (nodes/cdr.py); rclpy's own conversion of a long
        # trajectory holds the GIL, and with it the 1 kHz sample, for tens of ms (issue 19)
        self.create_subscription(MultiDOFJointTrajectory, '~/reference', self._on_reference,
                                 REFERENCE_QOS, raw=True)
        self.create_subscription(PointStamped, '~/target', self._on_target, 10)
        if self._wait_description:
            self.create_subscription(String, '/robot_description', self._on_description,
                                     LATCHED_QOS)
        self.create_service(Trigger, '~/reset_adaptation', self._on_reset)
        self.create_service(SetBool, '~/freeze_adaptation', self._on_freeze)
        self.create_service(Trigger, '~/save_weights', self._on_save_weights)
        # diagnostics are for people: on the steady clock, so they flow before sim time runs
        self.create_timer(values['diagnostics_period'], self._publish_diagnostics,
                          clock=Clock(clock_type=ClockType.STEADY_TIME))
        if self.rt is not None:
            # the C thread checks for stale states; the main thread drains its records
            self.loop.periodic(DRAIN_PERIOD, self.rt.drain)
        else:
            # the stale-state check runs beside the samples, on the steady clock
            self.loop.periodic(min(self.sup.settings.state_timeout / 4.0, 0.02),
                               self._check_stale)

    def _joint_names(self, values: dict) -> list:
        """The joints of the command, in order: rrp names its three; a URDF model's chain."""
        if self.kinematics is None:
            return list(values['joints'])
        return joint_names_from(values, self.kinematics)

    def _on_description(self, msg: String) -> None:
        """The URDF from /robot_description (latched): build the model once, then start."""
        if self.kinematics is not None:
            self.get_logger().info('/robot_description: ignored, a model is in use already '
                                   '(restart the node for another robot)',
                                   throttle_duration_sec=10.0)
            return
        try:
            values = read_schema(self, CONTROLLER_SCHEMA)
            kin = kinematics_from(values, msg.data)
            params = controller_params_from(values, kin)
        except ValueError as exc:
            self.get_logger().error(f'/robot_description refused: {exc}')
            return
        with self._handoff:
            self.kinematics, self.params, self.values = kin, params, values
            self.joints = self._joint_names(values)
            self._last_cmd = np.zeros(len(self.joints))
        self.get_logger().info(f'robot model from /robot_description: joints {self.joints}, '
                               f'x = {values["tip_frame"]} in {values["base_frame"]}')
        if self._autostart_pending:
            self._autostart_pending = False
            self.on_start()

    @staticmethod
    def _settings(v: dict) -> SupervisorSettings:
        return SupervisorSettings(state_timeout=float(v['state_timeout']),
                                  max_adaptation_dt=float(v['max_adaptation_dt']),
                                  fault_action=v['fault_action'])

    # -- lifecycle ------------------------------------------------------------------------
    def on_start(self) -> None:
        if self.kinematics is None:
            self._autostart_pending = bool(self.values['autostart'])
            self.get_logger().info('robot urdf: waiting for the URDF on /robot_description '
                                   '(std_msgs/String, transient local)')
            return
        if self.values['autostart']:
            for trigger, stays in ((self.trigger_configure, 'unconfigured'),
                                   (self.trigger_activate, 'inactive')):
                if trigger() != _S.SUCCESS:
                    self.get_logger().error(f'autostart failed; the controller stays '
                                            f'{stays} (see the reason above)')
                    return

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            return self._configure()
        except Exception as exc:        # a bug, not an input: say where, stay unconfigured
            import traceback
            frames = traceback.extract_tb(exc.__traceback__)
            # the deepest frame of this package, not numpy's or ctypes'
            where = next((f for f in reversed(frames) if 'ibnlf_ros' in f.filename), frames[-1])
            self.get_logger().error(f'configure failed: internal error {type(exc).__name__}: '
                                    f'{exc} ({where.filename}:{where.lineno})')
            self.on_cleanup(None)       # nothing half-configured stays behind
            return _S.FAILURE

    def _configure(self) -> TransitionCallbackReturn:
        if self.kinematics is None:
            self.get_logger().error('configure failed: no robot model yet (robot urdf: give '
                                    'robot_description, robot_description_file, or publish '
                                    '/robot_description)')
            return _S.FAILURE
        try:
            values = read_schema(self, CONTROLLER_SCHEMA)
            params = controller_params_from(values, self.kinematics)
            if values['law'] != 'iblf' and bool(np.any(params.box_center != 0.0)):
                raise ValueError(f"law {values['law']!r} knows only a box centred at the "
                                 f'origin, got box_center {params.box_center.tolist()}: use '
                                 "law 'iblf'")
            if self.hot_path == 'error':
                raise ValueError(f'hot_path {values["hot_path"]} cannot run here: '
                                 f'{self._hot_path_why}')
            # the law is read-only: iblf, or a model-free baseline for comparisons
            core = CompiledPath.make_core(params, self.kinematics) if self.rt is not None \
                else make_law(values['law'], params, self.kinematics)
            identity = weights_identity(values, self.kinematics, params=params)
            source = values['weights_file']
            if source:
                # refused unless it belongs to this basis, law, joints and model
                saved = read_weights(self._weights_path(source), identity)
                load_into(core, saved.W, saved.p_hat)
        except ValueError as exc:
            self.get_logger().error(f'configure failed: {exc}')
            return _S.FAILURE
        with self._handoff:
            self.values, self.params, self.core = values, params, core
            self._weights_identity, self._weights_source = identity, source
            self.refs = ReferenceManager()
            self._inbox = _Inbox()
            self._ref_peak = self._inbox_peak = None
            self.sup = Supervisor(self._settings(values))
            self._pending_event = self._event_msg()
            self.decimation = int(values['state_decimation'])
        if self.rt is not None:
            self.rt.configured(core, self._settings(values), self._pending_event)
            self._pending_event = None
        self._publish_box(params)
        nn = params.nn
        # l from the parameters: the compiled path's core has no numpy basis to ask
        size = nn.feature_count(self.kinematics.n)
        basis = (f'{nn.nodes} RBF nodes ({nn.centers})' if nn.basis == 'rbf' else
                 f'structured basis, lattice {list(nn.lattice)}, l = {size}'
                 if nn.basis == 'structured' else
                 f'{nn.basis} basis (the RRP arm\'s rigid-body regressor), l = {size}')
        start = (f'W_hat and p_hat from {self._weights_path(source)}' if source else
                 f'W_hat(0) = weight_initial = {params.weight_initial:g}')
        self.get_logger().info(f'configured: law {values["law"]}, joints {self.joints}, '
                               f'kc {params.kc.tolist()}, {basis}; {start}; hot_path '
                               f'{self.hot_path}')
        return _S.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        with self._handoff:
            self.sup.restart()
            self._active = True
        if self.rt is not None and not self.rt.activate():
            self.get_logger().error('activate failed: the compiled hot path does not answer '
                                    f'({self.rt.hp.error() or "its thread stopped"})')
            with self._handoff:
                self._active = False
            return _S.FAILURE
        topic = self.resolve_topic_name('/effort_controller/commands')   # remapped
        self.get_logger().info(f'active: publishing efforts on {topic}')
        return _S.SUCCESS

    def _stop_commanding(self, why: str) -> None:
        """Become inactive, publishing one zero effort as the last command."""
        with self._handoff:
            was = self._active
            self._active = False
            if was:
                self._last_cmd = np.zeros(len(self.joints))
                if self.rt is not None:      # the C thread publishes it, then stops
                    self.rt.stop_commanding()
                else:
                    self.cmd_pub.publish(command_msg(self._last_cmd, None))
        if was:
            self.get_logger().info(f'{why}: published a zero effort; no commands until '
                                   'activated')

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._stop_commanding('inactive')
        return _S.SUCCESS

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        with self._handoff:
            self.core = None
            self._weights_identity, self._weights_source = None, ''
            self.refs = ReferenceManager()
            self._ref_peak = self._inbox_peak = None
            self._inbox = _Inbox()
        if self.rt is not None:
            self.rt.clear()
        return _S.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._stop_commanding('shutting down')
        return _S.SUCCESS

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._stop_commanding('error')
        return _S.SUCCESS

    def _LifecycleNodeMixin__on_change_state(self, request, response):
        """The ~/change_state service. rclpy raises RCLError from inside the service for a
        transition not registered from the current state (an id, as launch sends them):
        answer success=False and stay in the current state instead of dying. (This
        overrides rclpy's name-mangled handler; test_ros_runtime fails if that changes.)"""
        try:
            return super()._LifecycleNodeMixin__on_change_state(request, response)
        except Exception as exc:       # noqa: BLE001 - rclpy's RCLError
            t = request.transition
            self.get_logger().warning(f'lifecycle transition id {t.id} label {t.label!r} '
                                      f'refused: {" ".join(str(exc).split())}')
            response.success = False
            return response

    def on_stop(self) -> None:
        """The process ends (SIGINT/SIGTERM): a zero effort goes out as the last command,
        and the node lingers up to 0.2 s for its readers to acknowledge it (a participant
        deleted right after a publish can take the sample with it); with lossless_outputs,
        up to 10 s until every output sample is acknowledged."""
        if self._active:
            self._stop_commanding('stopping')
            if self.rt is not None:
                self.rt.wait_acked(0.2)
            else:
                self.cmd_pub.wait_for_all_acked(Duration(nanoseconds=200_000_000))
        if self.rt is not None:
            self.rt.drain()                  # the last samples' state topics and reports
        if self.values.get('lossless_outputs'):
            # a simulation: every reader (a recorder behind after a stall) gets the tail
            end = time.monotonic() + 10.0
            if self.rt is not None:
                self.rt.wait_acked(10.0)
            for pub in [p for p in (self.cmd_pub, self.state_pub, *self.state_pubs.values())
                        if p is not None]:
                while not pub.wait_for_all_acked(Duration(nanoseconds=100_000_000)) and \
                        time.monotonic() < end:
                    pass
        if self.rt is not None:              # its rcl entities go before the node
            self.rt.destroy()

    def destroy_node(self):
        if self.rt is not None:
            self.rt.destroy()
        return super().destroy_node()

    # -- parameters (executor thread) -------------------------------------------------------
    def _state_checks(self, v: dict) -> list[str]:
        """Reasons that need the running state: the set must build, kc must hold against
        the current state and every reference in force or accepted. O(1): cached peaks."""
        if self.kinematics is None:
            return []                  # no model yet: configure builds and checks the set
        try:
            p = controller_params_from(v, self.kinematics)
        except ValueError as exc:
            return [str(exc)]
        with self._handoff:
            peak = _peak(self._ref_peak, self._inbox_peak)
        x_now = self._x_last
        if self.rt is not None:        # the C thread's, not the drain's (10 ms behind)
            x_rt = self.rt.last_x()
            x_now = x_rt if x_rt is not None else x_now
        x = None if x_now is None else x_now - p.box_center
        return self.sup.check_parameters(p.kc, x, peak)

    def _on_params_set(self, params) -> None:
        if self.kinematics is None:
            return
        values = read_schema(self, CONTROLLER_SCHEMA)
        entry = (values, controller_params_from(values, self.kinematics), self._event_msg())
        with self._handoff:
            self._inbox.params = entry
            core = self.core
        if self.rt is not None and core is not None:
            self.rt.new_params(core, entry, self._settings(values))
        self._publish_box(entry[1])

    def _event_msg(self) -> ParameterEvent:
        """The full parameter set as a ParameterEvent; the sample that first uses it stamps
        and publishes it on ~/parameters_in_effect (the analysis segments by it)."""
        m = ParameterEvent()
        m.node = self.get_fully_qualified_name()
        m.changed_parameters = [self.get_parameter(s.name).to_parameter_msg()
                                for s in CONTROLLER_SCHEMA]
        return m

    def _kc_in_force(self) -> np.ndarray:
        pending = self._inbox.params
        return (pending[1] if pending is not None else self.params).kc

    @property
    def _center(self) -> np.ndarray:
        """box_center (read-only: every cached peak is about it)."""
        return np.zeros(3) if self.params is None else self.params.box_center

    # -- markers (executor thread) ----------------------------------------------------------
    def _marker(self, kind: int, mid: int) -> Marker:
        m = Marker()
        m.header.frame_id = self.frame_id
        m.header.stamp = self.get_clock().now().to_msg()
        m.ns, m.id, m.type, m.action = 'ibnlf', mid, kind, Marker.ADD
        m.pose.orientation.w = 1.0
        return m

    def _publish_box(self, params) -> None:
        """~/constraint_box: the box |x_i - c_i| < kc_i, a translucent cube, latched."""
        m = self._marker(Marker.CUBE, 0)
        m.pose.position.x, m.pose.position.y, m.pose.position.z = params.box_center.tolist()
        m.scale.x, m.scale.y, m.scale.z = (2.0 * params.kc).tolist()
        m.color.r, m.color.g, m.color.b, m.color.a = 1.0, 0.3, 0.2, 0.25
        self.box_pub.publish(m)

    def _publish_path(self, traj: PointTrajectory) -> None:
        """~/reference_path: the accepted trajectory as a line strip, latched."""
        m = self._marker(Marker.LINE_STRIP, 1)
        n = PATH_POINTS if traj.t.size > 1 else 1
        ts = np.linspace(float(traj.t[0]), float(traj.t[-1]), n)
        xs = traj.sample(ts)[0] if n > 1 else traj.x[:1]
        m.points = [Point(x=float(a), y=float(b), z=float(c)) for a, b, c in xs]
        m.scale.x = 0.005
        m.color.r, m.color.g, m.color.b, m.color.a = 0.1, 0.4, 1.0, 1.0
        self.path_pub.publish(m)

    # -- point targets (executor thread) -----------------------------------------------------
    def _on_target(self, msg: PointStamped) -> None:
        """A goal point: a smooth move from where the reference is now, or refused."""
        reason = None
        goal = np.array([msg.point.x, msg.point.y, msg.point.z], dtype=float)
        v = self.values
        frame = msg.header.frame_id
        if self.params is None or self.core is None:
            reason = 'the controller is not configured'
        elif frame not in ('', self.frame_id):
            reason = (f'frame_id {frame!r} is not base_frame {self.frame_id!r} (targets are '
                      'not transformed)')
        else:
            reason = self.sup.check_target(goal, self._center, self._kc_in_force(),
                                           float(v['target_margin']))
        if reason is None:
            now = self._ref_now
            if now is None:                  # no sample yet: start from where the arm is
                x = self._x_last if self._x_last is not None else goal
                now = (x, np.zeros(3), np.zeros(3))
            try:
                traj = point_to_point(*now, goal, float(v['max_velocity']),
                                      float(v['max_acceleration']))
                peak = np.asarray(traj.peak_about(self._center), dtype=float)
            except ValueError as exc:
                reason = str(exc)
        counted = False                      # check_reference counts its own refusals
        if reason is None:
            with self._handoff:
                reason = self.sup.check_reference(peak, self._kc_in_force())
                counted = reason is not None
                if reason is None and self.rt is not None:
                    reason = self.rt.add_reference(None, traj, peak)
                elif reason is None:
                    self._inbox.references = self._inbox.references + [(None, traj, peak)]
                    self._inbox_peak = _peak(self._inbox_peak, peak)
        if reason is not None:
            if not counted:
                self.sup.refuse_reference()
            self._report(Event(WARN, f'target refused, reference kept: {reason}', True))
            return
        self._publish_path(traj)
        self._report(Event(OK, f'target accepted: {goal.tolist()} in {traj.end_time:.3g} s '
                           f'(max_velocity {v["max_velocity"]:g} m/s, max_acceleration '
                           f'{v["max_acceleration"]:g} m/s^2)', True))

    # -- reference (executor thread) --------------------------------------------------------
    def _on_reference(self, data: bytes) -> None:
        """~/reference, serialized: decoded without message objects (``trajectory_from_cdr``,
        the results and refusals of ``trajectory_from_msg``), checked exactly, handed over."""
        try:
            start, traj = trajectory_from_cdr(data)
            # exact, once per trajectory (about the box centre)
            peak = np.asarray(traj.peak_about(self._center), dtype=float)
        except (MessageError, ValueError) as exc:
            self.sup.refuse_reference()
            # the decoder's texts begin "reference refused: "; said once here
            why = str(exc).removeprefix('reference refused: ')
            self._report(Event(WARN, f'reference refused, previous one kept: {why}', True))
            return
        with self._handoff:
            reason = self.sup.check_reference(peak, self._kc_in_force())
            if reason is None and self.rt is not None:
                reason = self.rt.add_reference(start, traj, peak)
                if reason is not None:
                    self.sup.refuse_reference()
            elif reason is None:
                self._inbox.references = self._inbox.references + [(start, traj, peak)]
                self._inbox_peak = _peak(self._inbox_peak, peak)
        if reason is not None:
            self._report(Event(WARN, f'reference refused, previous one kept: {reason}', True))
            return
        self._publish_path(traj)
        self._report(Event(OK, f'reference accepted: {len(traj.t)} points over '
                           f'{traj.end_time:g} s', True))

    # -- services (executor thread) ---------------------------------------------------------
    def _on_reset(self, request, response):
        with self._handoff:
            if self.rt is not None:
                self.rt.reset()
            else:
                self._inbox.reset = True
        response.success = True
        response.message = 'W_hat and p_hat reset to their initial values at the next sample'
        self.get_logger().info(response.message)
        return response

    def _on_freeze(self, request, response):
        with self._handoff:
            if self.rt is not None:
                self.rt.freeze(bool(request.data))
            else:
                self._inbox.freeze = bool(request.data)
        response.success = True
        response.message = ('adaptation frozen' if request.data else 'adaptation running') + \
            ' from the next sample'
        self.get_logger().info(response.message)
        return response

    def _weights_path(self, name: str) -> Path:
        return Path(name).expanduser() if name else \
            default_weights_path(self.get_fully_qualified_name())

    def _on_save_weights(self, request, response):
        """~/save_weights: W_hat and p_hat as they are now, to weights_file (or the default
        path). The sample only waits for the copy (``_stepping``); the file is written here,
        in the executor thread."""
        with self._stepping:
            core, identity = self.core, self._weights_identity
            state = None if core is None or not hasattr(core, 'state') or self.rt is not None \
                else snapshot(core)
        if self.rt is not None and core is not None:
            # the C thread copies W and p_hat between two samples
            state = self.rt.snapshot()
            if state is None:
                response.success = False
                response.message = ('not saved: the compiled hot path did not copy the '
                                    'weights within 2 s')
                self.get_logger().error(response.message)
                return response
        path = self._weights_path(self.values['weights_file'])
        if state is None:
            response.success = False
            response.message = ('not saved: the controller is not configured, so there are '
                                'no weights' if core is None else
                                f'not saved: law {self.values["law"]!r} has no weights')
            self.get_logger().warning(response.message)
            return response
        W, p_hat = state
        # the compiled path's own count at the copy: its records reach self.samples only at
        # the next drain (every 10 ms), so self.samples can lag the copy by a few samples
        samples = self.rt.hp.counter(9) if self.rt is not None else self.samples
        info = {'source': 'ibnlf_controller ~/save_weights',
                'node': self.get_fully_qualified_name(), 'samples': samples,
                'weights_file_at_configure': self._weights_source,
                'saved_at': time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())}
        try:
            write_weights(path, W, p_hat, identity, info)
        except (OSError, ValueError) as exc:
            response.success = False
            response.message = f'not saved to {path}: {exc}'
            self.get_logger().error(response.message)
            return response
        response.success = True
        response.message = (f'saved W_hat ({W.shape[0]} x {W.shape[1]}, |W_hat| per axis '
                            f'{np.linalg.norm(W, axis=1).round(6).tolist()}) and p_hat '
                            f'{p_hat.round(6).tolist()} after {samples} samples to '
                            f'{path}')
        self.get_logger().info(response.message)
        return response

    # -- the control sample (main thread) ---------------------------------------------------
    def _pick_up(self, t_ns: int) -> None:
        """Apply what the executor thread handed over: O(1) under the lock, then outside."""
        box = self._inbox
        with self._handoff:
            entry, refs, reset, freeze = box.params, box.references, box.reset, box.freeze
            box.params, box.references, box.reset, box.freeze = None, [], False, None
            self._inbox_peak = None
        core = self.core
        if entry is not None:
            values, params, event = entry
            core.set_params(params)
            self.params, self.values = params, values
            self.sup.settings = self._settings(values)
            self.decimation = int(values['state_decimation'])
            self._pending_event = event
            self.get_logger().info('new parameters in effect from this sample on')
        for start, traj, _ in refs:
            self.refs.add(start, traj)
        if refs:
            peak = np.asarray(self.refs.bounds(self._center), dtype=float)
            with self._handoff:
                self._ref_peak = peak
        if reset:
            core.reset_adaptation()
        if freeze is not None:
            core.frozen = freeze
        if self._pending_event is not None:
            ev, self._pending_event = self._pending_event, None
            sec, nsec = divmod(t_ns, 1_000_000_000)
            ev.stamp.sec, ev.stamp.nanosec = sec, nsec
            self.params_pub.publish(ev)

    def _on_state(self, msg: JointState) -> None:
        if not self._active:
            self.ignored_states += 1
            return
        answered = stamp_ns(msg.header.stamp)
        try:
            q, dq, t_ns = joint_state_arrays(msg, self.joints)
        except MessageError as exc:
            self.sup.last_state_at = time.monotonic_ns()
            self._fault(f'bad JointState skipped: {exc}', answered)
            return
        dt, events = self.sup.on_state(t_ns, time.monotonic_ns())
        for e in events:
            self._report(e)
        with self._stepping:
            self._pick_up(t_ns)
        core = self.core
        if not self.refs.active:
            x_now = self.kinematics.fk(q)
            if np.all(np.abs(x_now - self._center) < self.params.kc):
                self.refs.add(t_ns, PointTrajectory([0.0], [x_now]))
                with self._handoff:
                    self._ref_peak = np.abs(x_now - self._center)
                self._report(Event(WARN, f'no reference yet: holding x = {x_now.tolist()}'))
        try:
            xd, dxd, ddxd = self.refs.sample(t_ns)
            with self._stepping:       # W and p_hat change in place here (22)-(23)
                tau, d = core.step(q, dq, xd, dxd, ddxd, dt)
        except (ValueError, ReferenceError_) as exc:
            self._fault(f'control step refused: {exc}', answered)
            return
        self._x_last = d.x[0]
        self._ref_now = (xd, dxd, ddxd)
        with self._handoff:
            if not self._active:
                return
            self._last_cmd = tau
            self.cmd_pub.publish(command_msg(tau, answered))
        self.samples += 1
        for e in self.sup.after_step(d, self.params.kc, self.params.effort_limit, dt):
            self._report(e)
        if self.samples % self.decimation == 0:
            self._publish_states([answered], state_values(d, xd)[None])

    def _publish_states(self, stamps_ns, values) -> None:
        """The states of samples stamped ``stamps_ns`` [ns] (m,) with ``values`` (m, 24) in
        the order of STATE_LABELS: ~/controller_state serialized (StateEncoder), and, if
        state_vector_topics, each sample's eight Vector3Stamped topics right after its
        message (a reader of both forms sees them sample by sample, as before)."""
        raws = self._state_enc.encode(stamps_ns, values)
        if not self.state_pubs:
            for raw in raws:
                self.state_pub.publish(raw.tobytes())
            return
        for raw, t_ns, v in zip(raws, np.ravel(stamps_ns).tolist(),
                                np.reshape(values, (-1, 24))):
            self.state_pub.publish(raw.tobytes())
            sec, nsec = divmod(int(t_ns), 1_000_000_000)
            for k, (name, pub) in enumerate(self.state_pubs.items()):
                mv = self._state_msgs[name]
                mv.header.stamp.sec, mv.header.stamp.nanosec = sec, nsec
                mv.vector.x, mv.vector.y, mv.vector.z = v[3 * k:3 * k + 3].tolist()
                pub.publish(mv)

    def _fault(self, reason: str, answered: int | None) -> None:
        """The fault action: zero (or the last) effort, marked as a fault, adaptation frozen
        for this sample, ERROR reported."""
        if self.core is not None:
            self.core.discard_pending()
        tau, event = self.sup.fault(reason, self._last_cmd)
        with self._handoff:
            if self._active:
                self._last_cmd = tau
                self.cmd_pub.publish(command_msg(tau, answered, fault=True))
        self._report(event)

    def _check_stale(self) -> None:
        if not self._active:
            return
        reason = self.sup.stale(time.monotonic_ns())
        if reason is not None:
            self._fault(reason, None)

    # -- diagnostics --------------------------------------------------------------------------
    def _report(self, event: Event) -> None:
        level, message = event.level, event.message
        if level >= self._window[0] or self._window[1] == 'running':
            self._window = (level, message)
        if level in (ERROR, WARN):
            # one line per kind of message and second (rclpy's throttle keys on this call
            # site, so it hid every other WARN of that second)
            line = self._log_throttle.admit(message, time.monotonic())
            if line is not None and level == ERROR:
                self.get_logger().error(line)
            elif line is not None:
                self.get_logger().warning(line)
        if event.urgent and time.monotonic() - self._last_diag > 0.1:
            self._publish_diagnostics(reset=False)

    def _publish_diagnostics(self, reset: bool = True) -> None:
        self._last_diag = time.monotonic()
        level, message = self._window
        if self.sup.stale_active:
            level, message = ERROR, 'stale state'
        st = DiagnosticStatus(level=bytes([level]), name=f'{self.get_name()}: control',
                              message=message, hardware_id=','.join(self.joints))
        p = self.params
        frozen = (self.rt.frozen if self.rt is not None else self.core.frozen) \
            if self.core is not None else False
        cmd_matched = self.rt.hp.subscription_count() if self.rt is not None else \
            self.cmd_pub.get_subscription_count()
        ref_active = self.rt.reference_active() if self.rt is not None else \
            (self.refs.active or bool(self._inbox.references))
        st.values = [KeyValue(key=k, value=str(v)) for k, v in (
            ('lifecycle_state', 'active' if self._active else
             ('inactive' if self.core is not None else 'unconfigured')),
            ('samples', self.samples), *self.sup.counts.items(),
            # the fewest matched readers of any output topic: a recorder matched on them all
            # (the demo waits for it before the plant starts)
            ('outputs_matched', min([cmd_matched] + [pub.get_subscription_count()
                                                     for pub in (self.state_pub,
                                                                 *self.state_pubs.values())])),
            ('ignored_states', self.ignored_states if self.rt is None else self.rt.hp.ignored),
            ('reference_active', ref_active),
            ('hot_path', self.hot_path),
            *((('dropped_records', self.rt.hp.dropped),) if self.rt is not None else ()),
            ('adaptation_frozen', frozen),
            ('kc', None if p is None else p.kc.tolist()),
            ('box_center', None if p is None else p.box_center.tolist()),
            ('last_fault', self.sup.last_fault))]
        arr = DiagnosticArray(status=[st])
        arr.header.stamp = self.get_clock().now().to_msg()
        try:
            self.diag_pub.publish(arr)
        except Exception:                      # noqa: BLE001 - diagnostics are best effort
            return
        if reset:
            self._window = (OK, 'running')


# The interpreter switches threads every SWITCH_INTERVAL s when both want to run (Python's
# default: 5 ms). The executor thread's Python work (validation, a reference's general decode
# path, diagnostics) then delays a sample by at most this; the cost is more frequent switches
# while both threads run, measured in docs/performance.md (benchmarks/run --only blackout).
SWITCH_INTERVAL = 0.0005
# glibc raises its mmap threshold to the size of each large block freed, up to 32 MB, so that
# after one 100,000-point reference every later array of that size comes from the heap and
# stays in the RSS when freed. A fixed threshold (the default's 128 KiB) keeps large arrays in
# their own mappings, returned to the system when the trajectory is gone.
_M_MMAP_THRESHOLD = -3


def tune_process() -> None:
    """The controller process's interpreter and allocator settings (see above)."""
    import ctypes
    import ctypes.util
    import sys
    sys.setswitchinterval(SWITCH_INTERVAL)
    try:
        libc = ctypes.CDLL(ctypes.util.find_library('c') or 'libc.so.6')
        libc.mallopt(_M_MMAP_THRESHOLD, 128 * 1024)
    except (OSError, AttributeError):      # not glibc: its defaults stay
        pass


def main(args=None) -> int:
    tune_process()
    return run_node(lambda ex: ControllerNode(ex), args, prog='ibnlf_controller')


if __name__ == '__main__':
    raise SystemExit(main())
