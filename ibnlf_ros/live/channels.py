"""What the live view shows, as plain data: the channel table, the derived JSON messages and
the parameter sets in force. No ROS, no Foxglove SDK (docs/live.md).

The controller's topics are forwarded as they are (``ros2msg`` schema, the publisher's CDR
bytes), so the app plots the very values the bag records. Three channels are derived here,
JSON encoded: ``/live/bounds`` (the box x_i in [c_i - kc_i, c_i + kc_i] of the set in force
at each shown sample), ``/live/parameter_changes`` (each set that came into force, with the
stamp of its first sample and what changed) and ``/live/scene`` (``foxglove.SceneUpdate``:
the box, the accepted path and the end-effector trail).
"""

from __future__ import annotations

import bisect
import json
import math
import struct
from collections import deque
from collections.abc import Sequence
from pathlib import Path

__all__ = ['STATE_TOPICS', 'FORWARDED', 'DERIVED', 'stamp_ns_of_cdr', 'time_json',
           'ParameterSets', 'Trail', 'bounds_message', 'change_message', 'scene_update',
           'scene_schema', 'BOUNDS_SCHEMA', 'CHANGE_SCHEMA', 'check_rate', 'dumps',
           'point_json', 'points_json']

# the controller's older state topics (docs/topics.md): ~/<name>, geometry_msgs/Vector3Stamped,
# published with state_vector_topics; the state itself is ~/controller_state (state_layout.py)
STATE_TOPICS = ('task_position', 'task_reference', 'tracking_error', 'velocity_error',
                'task_force', 'weight_norms', 'robust_gains', 'barrier_margin')
# forwarded topics besides the state topics: (topic relative to the controller or absolute,
# ROS type); latched ones are read with a latched subscription
FORWARDED = (('/diagnostics', 'diagnostic_msgs/msg/DiagnosticArray'),
             ('parameters_in_effect', 'rcl_interfaces/msg/ParameterEvent'),
             ('constraint_box', 'visualization_msgs/msg/Marker'),
             ('reference_path', 'visualization_msgs/msg/Marker'))
DERIVED = ('/live/bounds', '/live/parameter_changes', '/live/scene')

_TIME = {'type': 'object', 'title': 'time',
         'properties': {'sec': {'type': 'integer', 'minimum': 0},
                        'nsec': {'type': 'integer', 'minimum': 0, 'maximum': 999999999}}}
_VEC = {'type': 'object', 'properties': {k: {'type': 'number'} for k in 'xyz'}}
BOUNDS_SCHEMA = {
    'title': 'ibnlf_ros.Bounds', 'type': 'object',
    'description': 'The constraint box of the parameter set in force at a sample: '
                   'lower = c - kc, upper = c + kc per task axis',
    'properties': {'timestamp': _TIME, 'kc': {'type': 'array', 'items': {'type': 'number'}},
                   'center': {'type': 'array', 'items': {'type': 'number'}},
                   'lower': _VEC, 'upper': _VEC}}
CHANGE_SCHEMA = {
    'title': 'ibnlf_ros.ParameterChange', 'type': 'object',
    'description': 'A parameter set that came into force, stamped with its first sample',
    'properties': {'timestamp': _TIME, 'sample_time': {'type': 'number'},
                   'node': {'type': 'string'}, 'changed': {'type': 'object'},
                   'parameters': {'type': 'object'}}}


def check_rate(name: str, value: float, lo: float, hi: float) -> float:
    """``value`` as a rate in [lo, hi] Hz, or ValueError naming it."""
    if not (isinstance(value, (int, float)) and math.isfinite(value) and lo <= value <= hi):
        raise ValueError(f'{name} must be a number of Hz in [{lo:g}, {hi:g}], got {value!r}')
    return float(value)


def scene_schema() -> bytes:
    """The JSON schema of foxglove.SceneUpdate (schemas/jsonschema/SceneUpdate.json of the
    Foxglove SDK, MIT licence, shipped beside this module)."""
    return (Path(__file__).with_name('SceneUpdate.json')).read_bytes()


def stamp_ns_of_cdr(raw: bytes) -> int:
    """The header stamp [ns] of a CDR message that starts with std_msgs/Header (after the
    4-byte encapsulation header: int32 sec, uint32 nanosec), read without deserialising."""
    if len(raw) < 12:
        raise ValueError(f'a stamped CDR message has at least 12 bytes, got {len(raw)}')
    little = raw[1] == 1
    sec, nsec = struct.unpack_from('<iI' if little else '>iI', raw, 4)
    return sec * 1_000_000_000 + nsec


def time_json(t_ns: int) -> dict:
    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    return {'sec': sec, 'nsec': nsec}


class ParameterSets:
    """The controller's parameter sets in force, each from the stamp of its first sample
    (``~/parameters_in_effect``), so that every shown sample is judged by its own set."""

    def __init__(self) -> None:
        self._stamps: list[int] = []
        self._sets: list[dict] = []

    def __len__(self) -> int:
        return len(self._sets)

    def add(self, stamp_ns: int, values: dict) -> dict:
        """Record a set; returns the names whose values differ from the set before it
        (every name for the first set)."""
        i = bisect.bisect_right(self._stamps, stamp_ns)
        before = self._sets[i - 1] if i > 0 else {}
        self._stamps.insert(i, stamp_ns)
        self._sets.insert(i, dict(values))
        return {k: v for k, v in values.items() if before.get(k, object()) != v}

    def at(self, stamp_ns: int) -> dict | None:
        """The set in force at ``stamp_ns``: the latest one stamped at or before it (the
        first set for an earlier sample: a controller restarted with its history)."""
        if not self._sets:
            return None
        i = bisect.bisect_right(self._stamps, stamp_ns)
        return self._sets[max(i - 1, 0)]

    def latest(self) -> dict | None:
        return self._sets[-1] if self._sets else None


class Trail:
    """The last ``size`` end-effector positions shown (one per shown sample), each kept with
    its JSON text, so that a scene costs a join, not a serialisation of the whole trail. A
    sample older than the newest by up to ``RESTART_NS`` is skipped (two topics of one
    controller can arrive out of order); one older by more is a new run: a new trail."""

    RESTART_NS = 100_000_000          # 0.1 s, above any reordering at display rate

    def __init__(self, size: int) -> None:
        if not (isinstance(size, int) and size >= 2):
            raise ValueError(f'the trail needs at least 2 points, got {size!r}')
        self.points: deque = deque(maxlen=size)
        self.texts: deque = deque(maxlen=size)

    def add(self, stamp_ns: int, xyz: Sequence[float]) -> None:
        p = tuple(float(v) for v in xyz)
        if not all(math.isfinite(v) for v in p):
            return
        if self.points and self.points[-1][0] >= stamp_ns:
            if self.points[-1][0] - stamp_ns > self.RESTART_NS:   # a new run, a new trail
                self.points.clear()
                self.texts.clear()
            else:
                return
        self.points.append((stamp_ns, p))
        self.texts.append(point_json(p))


def point_json(p: Sequence[float]) -> str:
    """A foxglove.Point3 as JSON text (finite floats: repr is valid JSON)."""
    x, y, z = (float(v) for v in p[:3])
    return f'{{"x":{x!r},"y":{y!r},"z":{z!r}}}'


def points_json(points) -> str:
    return '[' + ','.join(point_json(p) for p in points) + ']'


def _xyz(v: Sequence[float]) -> dict:
    return {'x': float(v[0]), 'y': float(v[1]), 'z': float(v[2])}


def bounds_message(stamp_ns: int, kc: Sequence[float], center: Sequence[float]) -> dict:
    return {'timestamp': time_json(stamp_ns), 'kc': [float(k) for k in kc],
            'center': [float(c) for c in center],
            'lower': _xyz([c - k for c, k in zip(center, kc)]),
            'upper': _xyz([c + k for c, k in zip(center, kc)])}


def change_message(stamp_ns: int, node: str, changed: dict, values: dict) -> dict:
    return {'timestamp': time_json(stamp_ns), 'sample_time': stamp_ns / 1e9, 'node': node,
            'changed': changed, 'parameters': values}


_PRIMITIVES = ('arrows', 'cubes', 'spheres', 'cylinders', 'lines', 'triangles', 'texts',
               'models')
_IDENTITY = {'position': _xyz((0, 0, 0)), 'orientation': {'x': 0.0, 'y': 0.0, 'z': 0.0,
                                                           'w': 1.0}}


_POINTS = '"@points@"'


def _line(color, thickness: float) -> dict:
    return {'type': 0, 'pose': _IDENTITY, 'thickness': thickness, 'scale_invariant': True,
            'points': _POINTS[1:-1], 'color': color, 'colors': [], 'indices': []}


def scene_update(stamp_ns: int, frame_id: str, kc, center, path_json: str | None,
                 trail: Trail) -> bytes:
    """foxglove.SceneUpdate as JSON: the box (translucent cube), the accepted path (blue
    line; ``path_json`` from ``points_json``) and the end-effector trail (green line) with
    its head (a sphere), all in ``frame_id``. The point lists are spliced in as text."""
    t = time_json(stamp_ns)
    zero = {'sec': 0, 'nsec': 0}                # lifetime 0: until replaced

    def entity(eid: str, **prims) -> dict:
        e = {'timestamp': t, 'frame_id': frame_id, 'id': eid, 'lifetime': zero,
             'frame_locked': False, 'metadata': []}
        e.update({k: prims.get(k, []) for k in _PRIMITIVES})
        return e

    entities, splices = [], []
    if kc is not None:
        entities.append(entity('constraint_box', cubes=[{
            'pose': {'position': _xyz(center), 'orientation': _IDENTITY['orientation']},
            'size': _xyz([2.0 * k for k in kc]),
            'color': {'r': 1.0, 'g': 0.3, 'b': 0.2, 'a': 0.25}}]))
    if path_json:
        entities.append(entity('reference_path', lines=[
            _line({'r': 0.1, 'g': 0.4, 'b': 1.0, 'a': 1.0}, 2.0)]))
        splices.append(path_json)
    if trail.points:
        head = trail.points[-1][1]
        entities.append(entity('end_effector', lines=[
            _line({'r': 0.1, 'g': 0.8, 'b': 0.2, 'a': 1.0}, 3.0)],
            spheres=[{'pose': {'position': _xyz(head),
                               'orientation': _IDENTITY['orientation']},
                      'size': _xyz((0.03, 0.03, 0.03)),
                      'color': {'r': 0.1, 'g': 0.8, 'b': 0.2, 'a': 1.0}}]))
        splices.append('[' + ','.join(trail.texts) + ']')
    parts = dumps({'deletions': [], 'entities': entities}).decode().split(_POINTS)
    out = [parts[0]]
    for text, rest in zip(splices, parts[1:]):
        out += [text, rest]
    return ''.join(out).encode()


def dumps(msg: dict) -> bytes:
    return json.dumps(msg, separators=(',', ':'), allow_nan=False).encode()
