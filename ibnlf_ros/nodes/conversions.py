"""Message <-> array conversion for the nodes (thin, no control arithmetic).

Errors are ``MessageError`` with a reason that names the field, the value seen and what was
expected, for /diagnostics.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from builtin_interfaces.msg import Duration, Time
from geometry_msgs.msg import Transform, Twist, Vector3
from std_msgs.msg import Float64MultiArray, MultiArrayDimension
from trajectory_msgs.msg import MultiDOFJointTrajectory, MultiDOFJointTrajectoryPoint

from ..core.reference import PointTrajectory
from .cdr import MessageError

__all__ = ['MessageError', 'stamp_ns', 'ns_to_time', 'joint_state_arrays', 'trajectory_from_msg',
           'trajectory_to_msg', 'command_msg', 'command_stamp', 'command_is_fault']


def stamp_ns(t: Time) -> int:
    return int(t.sec) * 1_000_000_000 + int(t.nanosec)


def ns_to_time(ns: int) -> Time:
    return Time(sec=int(ns // 1_000_000_000), nanosec=int(ns % 1_000_000_000))


def joint_state_arrays(msg, joints: Sequence[str]):
    """(q, dq, stamp_ns) of the named joints, matched by name; MessageError otherwise."""
    names = list(msg.name)
    n = len(names)
    if len(msg.position) != n or len(msg.velocity) != n:
        raise MessageError(f'JointState arrays have lengths name={n}, position='
                           f'{len(msg.position)}, velocity={len(msg.velocity)}; expected all '
                           f'equal')
    index = {name: i for i, name in enumerate(names)}
    if len(index) != n:
        dup = sorted({name for name in names if names.count(name) > 1})
        raise MessageError(f'JointState names joints {dup} more than once: got names {names}, '
                           f'expected each name once')
    missing = [j for j in joints if j not in index]
    if missing:
        raise MessageError(f'JointState lacks joints {missing}: got names {names}, expected '
                           f'{list(joints)}')
    idx = [index[j] for j in joints]
    q = np.array([msg.position[i] for i in idx], dtype=float)
    dq = np.array([msg.velocity[i] for i in idx], dtype=float)
    if not (np.isfinite(q).all() and np.isfinite(dq).all()):
        raise MessageError(f'JointState not finite: position {q.tolist()}, velocity '
                           f'{dq.tolist()}')
    return q, dq, stamp_ns(msg.header.stamp)


def _xyz(vectors) -> np.ndarray:
    """(n, 3) from n Vector3 (a flat list converts several times faster than tuples)."""
    return np.array([c for v in vectors for c in (v.x, v.y, v.z)], dtype=float).reshape(-1, 3)


def _given_on_all(per_point: list, field: str) -> bool:
    """True when every point carries ``field`` (``per_point``: its sequence on each point),
    False when none does; MessageError when only some do (joint_trajectory_controller
    refuses that too: the interpolation is undefined)."""
    given = [len(f) > 0 for f in per_point]
    if all(given):
        return True
    if not any(given):
        return False
    with_, without = given.index(True), given.index(False)
    raise MessageError(f'reference point {without} has no {field} while point {with_} has; '
                       f'expected {field} on every point or on none')


def trajectory_from_msg(msg: MultiDOFJointTrajectory):
    """(start_ns or None for 'now', PointTrajectory); MessageError when malformed.

    One pass per field over the points (message attributes are slow to read in Python).
    """
    pts = msg.points
    if len(pts) == 0:
        raise MessageError('reference has no points; expected at least one')
    transforms = [p.transforms for p in pts]
    velocities = [p.velocities for p in pts]
    accelerations = [p.accelerations for p in pts]
    has_v = _given_on_all(velocities, 'velocities')
    has_a = _given_on_all(accelerations, 'accelerations')
    if has_a and not has_v:
        raise MessageError('reference has accelerations but no velocities; expected '
                           'velocities wherever accelerations are given (quintic), or '
                           'velocities alone (cubic)')
    k = next((k for k, tr in enumerate(transforms) if len(tr) == 0), None)
    if k is not None:
        raise MessageError(f'reference point {k} has no transforms; expected transforms[0]'
                           f'.translation = x_d')
    t = np.array([d.sec + 1e-9 * d.nanosec for d in (p.time_from_start for p in pts)])
    x = _xyz([tr[0].translation for tr in transforms])
    v = _xyz([tw[0].linear for tw in velocities]) if has_v else None
    a = _xyz([tw[0].linear for tw in accelerations]) if has_a else None
    try:
        traj = PointTrajectory(t, x, v, a)
    except ValueError as exc:
        raise MessageError(f'reference refused: {exc}') from None
    start = stamp_ns(msg.header.stamp)
    return (None if start == 0 else start), traj


def trajectory_to_msg(start_ns: int, t: np.ndarray, x: np.ndarray, dx: np.ndarray,
                      ddx: np.ndarray, frame_id: str = 'world') -> MultiDOFJointTrajectory:
    msg = MultiDOFJointTrajectory()
    msg.header.stamp = ns_to_time(start_ns)
    msg.header.frame_id = frame_id
    msg.joint_names = ['end_effector']
    for ti, xi, vi, ai in zip(t, x, dx, ddx):
        p = MultiDOFJointTrajectoryPoint()
        tr = Transform()
        tr.translation = Vector3(x=float(xi[0]), y=float(xi[1]), z=float(xi[2]))
        tr.rotation.w = 1.0
        p.transforms = [tr]
        p.velocities = [Twist(linear=Vector3(x=float(vi[0]), y=float(vi[1]), z=float(vi[2])))]
        p.accelerations = [Twist(linear=Vector3(x=float(ai[0]), y=float(ai[1]),
                                                z=float(ai[2])))]
        ns = int(round(ti * 1e9))
        p.time_from_start = Duration(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
        msg.points.append(p)
    return msg


def command_msg(tau, answered_ns: int | None, fault: bool = False) -> Float64MultiArray:
    """Efforts in the joints order. The dimension label says what the command is, for the
    lockstep plant (ros2_control's forward_command_controller ignores the layout):
    ``stamp=<ns>``, the answer to the state with that stamp; ``fault stamp=<ns>`` or
    ``fault``, the fault action's effort (never an answer); ``joints`` otherwise."""
    m = Float64MultiArray()
    m.data = [float(v) for v in tau]
    label = 'joints' if answered_ns is None else f'stamp={answered_ns}'
    if fault:
        label = 'fault' if answered_ns is None else f'fault {label}'
    m.layout.dim = [MultiArrayDimension(label=label, size=len(m.data), stride=len(m.data))]
    return m


def command_stamp(msg: Float64MultiArray) -> int | None:
    """The stamp of the state a command answers (also for a fault command), else None."""
    if not msg.layout.dim:
        return None
    label = msg.layout.dim[0].label.removeprefix('fault ')
    if label.startswith('stamp='):
        try:
            return int(label[6:])
        except ValueError:
            return None
    return None


def command_is_fault(msg: Float64MultiArray) -> bool:
    """A fault action's effort (see ``command_msg``): not an answer to any state."""
    return bool(msg.layout.dim) and msg.layout.dim[0].label.startswith('fault')
