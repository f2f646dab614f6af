"""``live [--host H] [--port P] [--controller NAME] [--rate HZ]``: the node ``ibnlf_live``, a
Foxglove view of a running controller (docs/live.md).

It serves the Foxglove WebSocket protocol with the official Foxglove SDK (imported here, at
start-up, so the other nodes never load it) and bridges the controller's ROS topics to it:

- The state topics are read at display rate (``--rate``, 50 Hz): best-effort, keep-last-1
  subscriptions that the node never waits on; every 1/rate s it takes the newest message of
  each and forwards its CDR bytes as they came (``ros2msg`` schema), so the controller's
  writers are never held up by the view and the loop does not slow down.
- Diagnostics, the parameter sets in force and the markers are forwarded as they come; the
  bounds, the parameter changes and a 3D scene (``foxglove.SceneUpdate``) are derived
  (``channels.py``).
- Parameters: the controller's parameters appear in the app's parameter panel. A value set
  there is sent to the controller's own ``set_parameters`` service, the one ``ros2 param set``
  calls, so it passes the same validation; a refusal comes back to the app as an error status
  with the controller's reason, and the panel keeps the old value. When the set comes into
  force the controller publishes it on ``~/parameters_in_effect``, stamped with its first
  sample; the view shows that stamp (status, ``/live/parameter_changes``) and the panel's new
  value.

It binds 127.0.0.1 unless told otherwise: another address serves the view (and the right to
set gains) to whoever can reach it, and is logged as a warning.
"""

from __future__ import annotations

import argparse
import ipaddress
import struct
import sys
import threading

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Vector3Stamped
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.msg import ParameterEvent, ParameterType, ParameterValue
from rcl_interfaces.srv import GetParameters, SetParameters
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
)
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import JointState
from visualization_msgs.msg import Marker

from ..bag.msgdefs import msgdef
from ..nodes.controller_node import LATCHED_QOS, PARAMETERS_QOS
from ..nodes.hotpath import DirectCallbackGroup, DirectLoop, StartupError, run_node, take_latest
from ..params.controller import CONTROLLER_NODE, CONTROLLER_SCHEMA
from ..state_layout import STATE_TOPIC, STATE_TYPE, StateLayoutError, columns, labels_of
from . import channels as C

__all__ = ['LiveNode', 'main', 'SAMPLE_QOS', 'ros_value', 'python_of', 'is_loopback',
           'parse_args']

# the state topics: never a back-pressure on the controller's writers, only the newest kept
SAMPLE_QOS = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST,
                        reliability=ReliabilityPolicy.BEST_EFFORT,
                        durability=DurabilityPolicy.VOLATILE)
DIAG_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)
SERVICE_TIMEOUT = 5.0
_PT = ParameterType


def is_loopback(host: str) -> bool:
    if host == 'localhost':
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def python_of(value: ParameterValue):
    """A ROS ParameterValue as plain Python (arrays as lists); None when NOT_SET."""
    t = value.type
    field = {_PT.PARAMETER_BOOL: 'bool_value', _PT.PARAMETER_INTEGER: 'integer_value',
             _PT.PARAMETER_DOUBLE: 'double_value', _PT.PARAMETER_STRING: 'string_value',
             _PT.PARAMETER_BOOL_ARRAY: 'bool_array_value',
             _PT.PARAMETER_INTEGER_ARRAY: 'integer_array_value',
             _PT.PARAMETER_DOUBLE_ARRAY: 'double_array_value',
             _PT.PARAMETER_STRING_ARRAY: 'string_array_value',
             _PT.PARAMETER_BYTE_ARRAY: 'byte_array_value'}.get(t)
    if field is None:
        return None
    v = getattr(value, field)
    return v if isinstance(v, (bool, int, float, str)) else list(v)


_EMPTY = {'double_array': _PT.PARAMETER_DOUBLE_ARRAY, 'int_array': _PT.PARAMETER_INTEGER_ARRAY,
          'string_array': _PT.PARAMETER_STRING_ARRAY}


def ros_value(value, declared: str | None = None) -> ParameterValue:
    """A value from the app as a ROS ParameterValue of its own type, as ``ros2 param set``
    types what it is given (4 is an integer, [1, 2.5] doubles); the node's own validation
    then judges it. ``declared`` (a schema type) types only an empty list. ValueError for a
    value no ROS parameter can hold."""
    v = ParameterValue()
    if isinstance(value, bool):
        v.type, v.bool_value = _PT.PARAMETER_BOOL, value
    elif isinstance(value, int):
        v.type, v.integer_value = _PT.PARAMETER_INTEGER, value
    elif isinstance(value, float):
        v.type, v.double_value = _PT.PARAMETER_DOUBLE, value
    elif isinstance(value, str):
        v.type, v.string_value = _PT.PARAMETER_STRING, value
    elif isinstance(value, list):
        if not value:
            v.type = _EMPTY.get(declared, _PT.PARAMETER_DOUBLE_ARRAY)
        elif all(isinstance(e, bool) for e in value):
            v.type, v.bool_array_value = _PT.PARAMETER_BOOL_ARRAY, value
        elif all(isinstance(e, int) and not isinstance(e, bool) for e in value):
            v.type, v.integer_array_value = _PT.PARAMETER_INTEGER_ARRAY, value
        elif all(isinstance(e, (int, float)) and not isinstance(e, bool) for e in value):
            v.type, v.double_array_value = _PT.PARAMETER_DOUBLE_ARRAY, [float(e) for e in value]
        elif all(isinstance(e, str) for e in value):
            v.type, v.string_array_value = _PT.PARAMETER_STRING_ARRAY, value
        else:
            raise ValueError(f'a ROS parameter array holds one type, got {value!r}')
    else:
        raise ValueError(f'a ROS parameter cannot hold {value!r} ({type(value).__name__})')
    return v


def parse_args(argv: list[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog='live', description=__doc__.split('\n\n')[0])
    ap.add_argument('--host', default='127.0.0.1',
                    help='address to bind (default 127.0.0.1: this machine only; another '
                         'address lets anyone who reaches it watch and set gains)')
    ap.add_argument('--port', type=int, default=8765, help='TCP port (default 8765; 0: any)')
    ap.add_argument('--controller', default='/' + CONTROLLER_NODE,
                    help='fully qualified name of the controller node (default '
                         f'/{CONTROLLER_NODE})')
    ap.add_argument('--rate', type=float, default=50.0,
                    help='display rate of the state channels [Hz] (default 50)')
    ap.add_argument('--scene-rate', type=float, default=10.0,
                    help='rate of the 3D scene [Hz] (default 10)')
    ap.add_argument('--trail', type=int, default=1500,
                    help='end-effector trail length in shown samples (default 1500)')
    a = ap.parse_args(argv)
    if not 0 <= a.port <= 65535:
        ap.error(f'--port must be in [0, 65535], got {a.port}')
    try:
        C.check_rate('--rate', a.rate, 1.0, 1000.0)
        C.check_rate('--scene-rate', a.scene_rate, 0.1, 100.0)
        C.Trail(a.trail)
    except ValueError as exc:
        ap.error(str(exc))
    name = a.controller.rstrip('/')
    if not name.startswith('/') or name == '':
        ap.error(f'--controller must be a fully qualified node name like /{CONTROLLER_NODE}, '
                 f'got {a.controller!r}')
    a.controller = name
    return a


class _Listener:
    """The SDK's server callbacks (its own threads), handed to the node."""

    def __init__(self, node: LiveNode) -> None:
        self.node = node

    def on_subscribe(self, client, channel) -> None:
        self.node.subscribed(client.id, channel.id, True)

    def on_unsubscribe(self, client, channel) -> None:
        self.node.subscribed(client.id, channel.id, False)

    def on_get_parameters(self, client, param_names, request_id=None):
        return self.node.get_for_app(param_names)

    def on_set_parameters(self, client, parameters, request_id=None):
        return self.node.set_from_app(parameters)


class LiveNode(Node):
    def __init__(self, executor, opts: argparse.Namespace) -> None:
        super().__init__('ibnlf_live')
        # lazily: only this node needs the SDK
        import foxglove
        from foxglove import Channel, Schema
        self._fx = foxglove
        self.opts = opts
        self.loop = DirectLoop(self, executor)
        self.ctrl = opts.controller
        self.specs = {s.name: s for s in CONTROLLER_SCHEMA}
        self._lock = threading.Lock()           # executor thread vs. the loop and the SDK
        self.sets = C.ParameterSets()
        self.trail = C.Trail(opts.trail)
        self.path_json: str | None = None           # the accepted path, as JSON points
        self.frame_id = 'world'
        self.shown = 0
        self.forwarded = 0
        self._subs: dict[int, set] = {}         # client id -> subscribed channel ids
        self._last_t: int | None = None
        # latched on the ROS side, so latched here: what a newly subscribed client gets
        self._latched: dict[str, list] = {}     # channel topic -> [(raw, log_time)]
        self._resend: set[int] = set()          # channel ids subscribed since the last poll

        ctx = foxglove.Context()
        self.ctx = ctx
        try:
            self.server = foxglove.start_server(
                name='ibnlf_ros live', host=opts.host, port=opts.port, context=ctx,
                capabilities=[foxglove.Capability.Parameters, foxglove.Capability.Time],
                server_listener=_Listener(self))
        except Exception as exc:               # noqa: BLE001 - port in use, bad address
            raise StartupError(f'live: cannot serve on {opts.host}:{opts.port}: '
                               f'{" ".join(str(exc).split())}') from None
        self.url = f'ws://{opts.host}:{self.server.port}'
        if not is_loopback(opts.host):
            self.get_logger().warning(
                f'serving on {opts.host}, not loopback: everyone who reaches '
                f'{opts.host}:{self.server.port} can watch and SET THE GAINS of {self.ctrl}')

        def ros_channel(topic: str, typename: str):
            return Channel(topic, message_encoding='cdr', context=ctx, schema=Schema(
                name=typename, encoding='ros2msg', data=msgdef(typename).encode()))

        def json_channel(topic: str, name: str, schema: bytes):
            return Channel(topic, message_encoding='json', context=ctx,
                           schema=Schema(name=name, encoding='jsonschema', data=schema))

        group = DirectCallbackGroup()          # the executor never waits on these
        self._state = []
        # ~/controller_state (one labelled message a sample), then the eight older
        # Vector3Stamped topics (a controller with state_vector_topics, or an older one)
        topic = f'{self.ctrl}/{STATE_TOPIC}'
        sub = self.create_subscription(JointState, topic, lambda m: None, SAMPLE_QOS,
                                       raw=True, callback_group=group)
        self._state.append((STATE_TOPIC, sub, ros_channel(topic, STATE_TYPE)))
        self._state_cols = None                # (labels, task_position columns)
        for name in C.STATE_TOPICS:
            topic = f'{self.ctrl}/{name}'
            sub = self.create_subscription(Vector3Stamped, topic, lambda m: None, SAMPLE_QOS,
                                           raw=True, callback_group=group)
            self._state.append((name, sub, ros_channel(topic, 'geometry_msgs/msg/'
                                                       'Vector3Stamped')))
        self._fwd = {}
        for rel, typename in C.FORWARDED:
            topic = rel if rel.startswith('/') else f'{self.ctrl}/{rel}'
            self._fwd[rel] = ros_channel(topic, typename)
        self.ch_bounds = json_channel('/live/bounds', 'ibnlf_ros.Bounds',
                                      C.dumps(C.BOUNDS_SCHEMA))
        self.ch_changes = json_channel('/live/parameter_changes', 'ibnlf_ros.ParameterChange',
                                       C.dumps(C.CHANGE_SCHEMA))
        self.ch_scene = json_channel('/live/scene', 'foxglove.SceneUpdate', C.scene_schema())
        self._by_id = {ch.id(): ch for ch in (*self._fwd.values(), self.ch_changes)}

        self.create_subscription(DiagnosticArray, '/diagnostics', self._on_diagnostics,
                                 DIAG_QOS, raw=True)
        self.create_subscription(ParameterEvent, f'{self.ctrl}/parameters_in_effect',
                                 self._on_in_effect, PARAMETERS_QOS, raw=True)
        self.create_subscription(Marker, f'{self.ctrl}/constraint_box',
                                 lambda raw: self._forward('constraint_box', raw, latch=1),
                                 LATCHED_QOS, raw=True)
        self.create_subscription(Marker, f'{self.ctrl}/reference_path', self._on_path,
                                 LATCHED_QOS, raw=True)
        self.set_cli = self.create_client(SetParameters, f'{self.ctrl}/set_parameters')
        self.get_cli = self.create_client(GetParameters, f'{self.ctrl}/get_parameters')
        self.diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self.loop.periodic(1.0 / opts.rate, self._poll)
        self.loop.periodic(1.0 / opts.scene_rate, self._publish_scene)
        self.create_timer(1.0, self._publish_diagnostics,
                          clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.get_logger().info(
            f'serving the live view of {self.ctrl} on {self.url} (Foxglove: open connection, '
            f'Foxglove WebSocket); state channels at {opts.rate:g} Hz')

    # -- forwarding -------------------------------------------------------------------------
    def _forward(self, rel: str, raw: bytes, log_time: int | None = None,
                 latch: int = 0) -> None:
        """Forward ``raw``; ``latch`` > 0 keeps the last ``latch`` messages for clients that
        subscribe later."""
        # in the samples' time base (sim or wall time), so the app orders them with the samples
        if log_time is None:
            log_time = self._last_t if self._last_t is not None else 0
        self._log(self._fwd[rel], raw, log_time, latch)
        self.forwarded += 1

    def _log(self, ch, raw: bytes, log_time: int, latch: int = 0) -> None:
        ch.log(raw, log_time=log_time)
        if latch:
            with self._lock:
                kept = self._latched.setdefault(ch.topic(), [])
                kept.append((raw, log_time))
                del kept[:-latch]

    def _send_latched(self) -> None:
        """The latched messages again, on each channel a client subscribed to since the last
        poll (the SDK sends to every subscriber of a channel: an earlier one gets them twice,
        as a latched ROS topic repeats itself to a late subscriber)."""
        with self._lock:
            ids, self._resend = self._resend, set()
            todo = [(self._by_id[i], list(self._latched.get(self._by_id[i].topic(), [])))
                    for i in ids if i in self._by_id]
        for ch, kept in todo:
            for raw, log_time in kept:
                ch.log(raw, log_time=log_time)

    def _poll(self) -> None:
        """Every 1/rate s: the newest sample of each state topic, forwarded as it came."""
        if self._resend:
            self._send_latched()
        x = None
        t_max = None
        for name, sub, ch in self._state:
            got = take_latest(sub)
            if got is None:
                continue
            raw = got[0]
            t = C.stamp_ns_of_cdr(raw)
            ch.log(raw, log_time=t)
            t_max = t if t_max is None else max(t_max, t)
            if name == STATE_TOPIC:
                x = (t,) + self._position_of(raw, ch.topic())
            elif name == 'task_position' and x is None:
                m = deserialize_message(raw, Vector3Stamped)
                x = (t, m.header.frame_id, (m.vector.x, m.vector.y, m.vector.z))
        if x is not None and x[2] is not None:
            t, frame, xyz = x
            self.shown += 1
            self.frame_id = frame or self.frame_id
            self.trail.add(t, xyz)
            with self._lock:
                s = self.sets.at(t)
            if s is not None and 'kc' in s:
                self.ch_bounds.log(C.dumps(C.bounds_message(t, s['kc'], s.get(
                    'box_center', [0.0, 0.0, 0.0]))), log_time=t)
        if t_max is not None and t_max != self._last_t:
            self._last_t = t_max
            self.server.broadcast_time(t_max)

    def _position_of(self, raw: bytes, topic: str):
        """(frame_id, x) of a ~/controller_state message; (None, None) for a layout without
        task_position (warned once a while): it is still forwarded as it came."""
        try:
            _, frame, labels, off, n = labels_of(raw, topic)
            if self._state_cols is None or self._state_cols[0] != labels:
                self._state_cols = (labels, columns(labels, ['task_position'], topic)[
                    'task_position'])
        except StateLayoutError as exc:
            self.get_logger().warning(f'no trail from {exc}', throttle_duration_sec=10.0)
            return None, None
        values = struct.unpack_from(f'<{n}d', raw, off)
        return frame, tuple(values[i] for i in self._state_cols[1])

    def _publish_scene(self) -> None:
        if self._last_t is None:
            return
        with self._lock:
            s = self.sets.latest() or {}
            path = self.path_json
        msg = C.scene_update(self._last_t, self.frame_id, s.get('kc'),
                             s.get('box_center', [0.0, 0.0, 0.0]), path, self.trail)
        self.ch_scene.log(msg, log_time=self._last_t)

    def _on_diagnostics(self, raw: bytes) -> None:
        self._forward('/diagnostics', raw)

    def _on_path(self, raw: bytes) -> None:
        m = deserialize_message(raw, Marker)
        text = C.points_json([(p.x, p.y, p.z) for p in m.points])
        with self._lock:
            self.path_json = text
        self._forward('reference_path', raw, latch=1)

    def _on_in_effect(self, raw: bytes) -> None:
        """A parameter set came into force at the sample its stamp names."""
        m = deserialize_message(raw, ParameterEvent)
        t = m.stamp.sec * 1_000_000_000 + m.stamp.nanosec
        values = {p.name: python_of(p.value) for p in m.changed_parameters}
        with self._lock:
            first = len(self.sets) == 0
            changed = self.sets.add(t, values)
        self._forward('parameters_in_effect', raw, log_time=t, latch=PARAMETERS_QOS.depth)
        self._log(self.ch_changes, C.dumps(C.change_message(t, m.node, changed, values)), t,
                  latch=PARAMETERS_QOS.depth)
        if first or not changed:
            return
        self.server.publish_parameter_values(
            [self._fx.Parameter(self._app_name(k), value=v) for k, v in changed.items()])
        text = ', '.join(f'{k} = {v}' for k, v in changed.items())
        self.server.publish_status(f'{self.ctrl}: {text} in force from the sample at '
                                   f't = {t / 1e9:.6f} s', self._fx.StatusLevel.Info,
                                   id='parameters_in_effect')
        self.get_logger().info(f'in force from t = {t / 1e9:.6f} s: {text}')

    # -- the app's parameter panel (SDK threads) ---------------------------------------------
    def _app_name(self, name: str) -> str:
        return f'{self.ctrl}.{name}'                 # as foxglove_bridge names them

    def _call(self, cli, request):
        if not cli.wait_for_service(timeout_sec=SERVICE_TIMEOUT):
            raise TimeoutError(f'{cli.srv_name} is not available (is {self.ctrl} running?)')
        done = threading.Event()
        fut = cli.call_async(request)
        fut.add_done_callback(lambda f: done.set())
        if not done.wait(SERVICE_TIMEOUT):
            cli.remove_pending_request(fut)
            raise TimeoutError(f'{cli.srv_name} did not answer within {SERVICE_TIMEOUT:g} s')
        return fut.result()

    def _current(self, names: list[str]) -> list:
        res = self._call(self.get_cli, GetParameters.Request(names=names))
        return [self._fx.Parameter(self._app_name(n), value=python_of(v))
                for n, v in zip(names, res.values) if python_of(v) is not None]

    def get_for_app(self, app_names: list[str]) -> list:
        names = [s.name for s in CONTROLLER_SCHEMA]
        if app_names:
            names = [n for n in names if self._app_name(n) in app_names]
        try:
            return self._current(names)
        except TimeoutError as exc:
            self.server.publish_status(str(exc), self._fx.StatusLevel.Warning, id='get')
            return []

    def set_from_app(self, parameters: list) -> list:
        """Each value goes to the controller's set_parameters service, one at a time, as
        ``ros2 param set`` sends it; the reply is the value the controller holds after."""
        prefix = self.ctrl + '.'
        names = []
        for p in parameters:
            value = p.get_value()
            name = p.name[len(prefix):] if p.name.startswith(prefix) else None
            if name not in self.specs:
                self._refused(p.name, value, f'no such parameter of {self.ctrl}')
                continue
            names.append(name)
            try:
                msg = ParameterMsg(name=name, value=ros_value(value, self.specs[name].type))
                res = self._call(self.set_cli, SetParameters.Request(parameters=[msg]))
            except (ValueError, TimeoutError) as exc:
                self._refused(p.name, value, str(exc))
                continue
            r = res.results[0]
            if r.successful:
                self.server.remove_status([f'set {p.name}'])
                self.server.publish_status(f'{p.name} = {value!r} accepted by {self.ctrl}; in '
                                           'force from its next sample',
                                           self._fx.StatusLevel.Info, id='set')
                self.get_logger().info(f'{p.name} = {value!r} accepted')
            else:
                self._refused(p.name, value, r.reason)
        try:
            return self._current(names)
        except TimeoutError as exc:
            self.server.publish_status(str(exc), self._fx.StatusLevel.Error, id='set')
            return []

    def _refused(self, app_name: str, value, reason: str) -> None:
        text = f'{app_name} = {value!r} refused, the old value stays: {reason}'
        self.server.publish_status(text, self._fx.StatusLevel.Error, id=f'set {app_name}')
        self.get_logger().warning(text)

    def subscribed(self, client: int, channel: int, on: bool) -> None:
        with self._lock:
            chans = self._subs.setdefault(client, set())
            (chans.add if on else chans.discard)(channel)
            if not chans:
                del self._subs[client]
            if on:
                self._resend.add(channel)

    # -- diagnostics --------------------------------------------------------------------------
    def _publish_diagnostics(self) -> None:
        with self._lock:
            clients = len(self._subs)
            channels = sum(len(c) for c in self._subs.values())
        st = DiagnosticStatus(level=DiagnosticStatus.OK, name=f'{self.get_name()}: view',
                              message=f'serving {self.url}: {clients} subscribed clients',
                              hardware_id=self.url)
        st.values = [KeyValue(key=k, value=str(v)) for k, v in (
            ('url', self.url), ('subscribed_clients', clients),
            ('subscriptions', channels), ('shown_samples', self.shown),
            ('forwarded', self.forwarded), ('controller', self.ctrl),
            ('parameter_sets', len(self.sets)))]
        arr = DiagnosticArray(status=[st])
        arr.header.stamp = self.get_clock().now().to_msg()
        self.diag_pub.publish(arr)

    def on_start(self) -> None:
        self._publish_diagnostics()

    def on_stop(self) -> None:
        self.server.stop()


def main(argv=None) -> int:
    from rclpy.utilities import remove_ros_args
    argv = list(sys.argv if argv is None else argv)
    opts = parse_args(remove_ros_args(argv)[1:])
    return run_node(lambda ex: LiveNode(ex, opts), argv, prog='live')


if __name__ == '__main__':
    raise SystemExit(main())
