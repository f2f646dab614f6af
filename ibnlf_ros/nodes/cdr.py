"""``trajectory_msgs/MultiDOFJointTrajectory`` straight from its CDR bytes, with numpy.

The controller takes ``~/reference`` serialized (a raw subscription) and decodes it here,
so that no Python message object is ever built: rclpy's own conversion of a 3,001-point
trajectory builds some 20,000 objects in C while it holds the GIL, and the 1 kHz sample
waits that long (issue 19). ``trajectory_from_cdr(data)`` gives exactly what
``conversions.trajectory_from_msg(deserialize_message(data))`` gives: the same start, the
same arrays bit for bit, the same ``MessageError`` for every message that deserializes; and a
``MessageError`` naming the byte offset, the value seen and what was expected for bytes that
are no MultiDOFJointTrajectory at all (truncated, a sequence longer than what remains, an
unknown encapsulation). Nothing is allocated before the bytes are known to hold it.

The layout is plain CDR (XCDR1, what rmw_fastrtps and rmw_cyclonedds send): a 4-byte
encapsulation header (``00 01`` little-endian, ``00 00`` big-endian, then 2 option bytes),
then every primitive aligned to its size (doubles to 8) relative to the byte after that
header, and a sequence or string as a uint32 count followed by its elements (a string's count
includes its NUL). Per point: ``transforms`` (Transform: 7 doubles), ``velocities`` and
``accelerations`` (Twist: 6 doubles), ``time_from_start`` (int32 sec, uint32 nanosec).

The work is O(1) Python for the common case, where points 1..K-1 all carry the same number of
transforms, velocities and accelerations and so sit at one fixed stride (every uniform
message, whatever its point 0 and its string lengths): the count fields of all points are
checked at once, and the numbers gathered with strided numpy views. Any other message takes
the general path, one short Python loop over the points to find where each one lies, then
the same vectorised gathers. Only ROS-free modules are imported (the unit tests need no
ROS); ``conversions`` re-exports ``MessageError`` from here.
"""

from __future__ import annotations

import numpy as np

from ..core.reference import PointTrajectory

__all__ = ['MessageError', 'trajectory_from_cdr', 'reference_arrays']

# sizes in CDR
_TRANSFORM = 7 * 8          # translation (3) + rotation (4) doubles
_TWIST = 6 * 8              # linear (3) + angular (3) doubles
_MIN_POINT = 3 * 4 + 8      # three empty sequences and the Duration
_ENCAPSULATIONS = {b'\x00\x01': '<', b'\x00\x00': '>'}    # CDR_LE, CDR_BE


class MessageError(ValueError):
    """A message that cannot be used; the text says why."""


def _malformed(at: int, what: str) -> MessageError:
    return MessageError(f'reference refused: malformed CDR at byte {at}: {what}; expected a '
                        f'serialized trajectory_msgs/MultiDOFJointTrajectory')


class _Reader:
    """Scalars and skips over the buffer, every read checked against its end."""

    def __init__(self, data: bytes, order: str) -> None:
        self.data, self.n, self.pos = data, len(data), 4
        self.order = order

    def align(self, size: int) -> None:
        self.pos += (-(self.pos - 4)) % size

    def need(self, nbytes: int, what: str) -> None:
        if self.pos + nbytes > self.n:
            raise _malformed(self.pos, f'{what} needs {nbytes} bytes, only '
                                       f'{max(self.n - self.pos, 0)} remain (message of '
                                       f'{self.n} bytes)')

    def u32(self, what: str) -> int:
        self.align(4)
        self.need(4, what)
        v = int.from_bytes(self.data[self.pos:self.pos + 4],
                           'little' if self.order == '<' else 'big')
        self.pos += 4
        return v

    def i32(self, what: str) -> int:
        v = self.u32(what)
        return v - (1 << 32) if v >= 1 << 31 else v

    def count(self, what: str, min_size: int) -> int:
        """A sequence's length, refused when its smallest elements could not fit."""
        at = self.pos + (-(self.pos - 4)) % 4
        k = self.u32(f'the length of {what}')
        if k * min_size > self.n - self.pos:
            raise _malformed(at, f'{what} declares {k} elements of at least {min_size} bytes, '
                                 f'but only {self.n - self.pos} bytes remain')
        return k

    def string(self, what: str) -> None:
        k = self.count(what, 1)
        self.pos += k

    def point(self, k: int):
        """(counts (nt, nv, na), offsets of transforms[0], velocities[0], accelerations[0],
        time_from_start) of point ``k`` at the current position; moves past it."""
        counts, offs = [], []
        for field, size in (('transforms', _TRANSFORM), ('velocities', _TWIST),
                            ('accelerations', _TWIST)):
            c = self.count(f'points[{k}].{field}', size)
            if c:
                self.align(8)
                self.need(c * size, f'points[{k}].{field}')
            offs.append(self.pos)
            self.pos += c * size
            counts.append(c)
        self.align(4)
        self.need(8, f'points[{k}].time_from_start')
        offs.append(self.pos)
        self.pos += 8
        return counts, offs


def _header(data) -> tuple[_Reader, int, int]:
    """The reader positioned at the first point, the start stamp in ns, and K."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise MessageError(f'reference refused: expected the serialized message as bytes, got '
                           f'{type(data).__name__}')
    data = bytes(data) if not isinstance(data, bytes) else data
    if len(data) < 4:
        raise _malformed(0, f'the encapsulation header needs 4 bytes, the message has '
                            f'{len(data)}')
    order = _ENCAPSULATIONS.get(data[:2])
    if order is None:
        raise _malformed(0, f'encapsulation {data[:2].hex(" ")} is not plain CDR (00 01 '
                            f'little-endian or 00 00 big-endian)')
    r = _Reader(data, order)
    sec = r.i32('header.stamp.sec')
    nsec = r.u32('header.stamp.nanosec')
    r.string('header.frame_id')
    _strings(r, r.count('joint_names', 4), 'joint_names')
    npts = r.count('points', _MIN_POINT)
    return r, sec * 1_000_000_000 + nsec, npts


def _strings(r: _Reader, n: int, what: str) -> None:
    """Skip a sequence of n strings: at once when they all have the length of the first
    (one name, or names of one length), one by one otherwise."""
    if n > 1:
        r.align(4)
        r.need(4, f'the length of {what}[0]')
        first = int(np.frombuffer(r.data, dtype=r.order + 'u4', count=1, offset=r.pos)[0])
        stride = 4 + first + (-first) % 4
        if r.pos + n * stride <= r.n:
            u4 = np.frombuffer(r.data, dtype=r.order + 'u4', count=r.n // 4)
            lengths = u4[(r.pos + np.arange(n, dtype=np.int64) * stride) // 4]
            if (lengths == first).all():
                r.pos += (n - 1) * stride + 4 + first
                return
    for j in range(n):
        r.string(f'{what}[{j}]')


def _layout(r: _Reader, npts: int):
    """Per point: the counts (K, 3) and the byte offsets (K, 4) of transforms[0],
    velocities[0], accelerations[0] and time_from_start (of a field that is empty on a point,
    the offset is where it would be; it is never read)."""
    c0, o0 = r.point(0)
    if npts == 1:
        return np.array([c0]), np.array([o0])
    s1 = r.pos
    c1, o1 = r.point(1)
    stride = r.pos - s1
    rest = npts - 1
    # points 1..K-1 at one stride: a stride of whole 8-byte words (or a point without
    # doubles) keeps the alignment, so equal counts give equal layouts (each count is checked
    # where the fields before it end in a point like point 1)
    if (stride % 8 == 0 or not any(c1)) and s1 + rest * stride <= r.n:
        u4 = np.frombuffer(r.data, dtype=r.order + 'u4', count=r.n // 4)
        base = (s1 + np.arange(rest, dtype=np.int64) * stride) // 4
        same = np.ones(rest, dtype=bool)
        for off, c in zip(_count_offsets(s1, c1), c1):
            same &= u4[base + (off - s1) // 4] == c
        if same.all():
            counts = np.empty((npts, 3), dtype=np.int64)
            counts[0], counts[1:] = c0, c1
            offs = np.empty((npts, 4), dtype=np.int64)
            offs[0] = o0
            offs[1:] = np.asarray(o1, dtype=np.int64) + (base * 4 - s1)[:, None]
            r.pos = s1 + rest * stride
            return counts, offs
    # the general path: walk the points one by one
    counts, offs = [c0, c1], [o0, o1]
    for k in range(2, npts):
        c, o = r.point(k)
        counts.append(c)
        offs.append(o)
    return np.array(counts, dtype=np.int64), np.array(offs, dtype=np.int64)


def _count_offsets(start: int, counts) -> list[int]:
    """Byte offsets of the three count fields of a point at ``start`` with ``counts``."""
    pos, out = start, []
    for c, size in zip(counts, (_TRANSFORM, _TWIST, _TWIST)):
        pos += (-(pos - 4)) % 4
        out.append(pos)
        pos += 4
        if c:
            pos += (-(pos - 4)) % 8
            pos += c * size
    return out


def _given_on_all(given: np.ndarray, field: str) -> bool:
    """As ``conversions._given_on_all``, on a boolean per point."""
    if given.all():
        return True
    if not given.any():
        return False
    with_, without = int(np.argmax(given)), int(np.argmax(~given))
    raise MessageError(f'reference point {without} has no {field} while point {with_} has; '
                       f'expected {field} on every point or on none')


def reference_arrays(data):
    """(start_ns or None, t, x, v or None, a or None) of a serialized reference: the checks
    of ``trajectory_from_msg`` up to the PointTrajectory itself; MessageError otherwise."""
    r, start, npts = _header(data)
    if npts == 0:
        raise MessageError('reference has no points; expected at least one')
    counts, offs = _layout(r, npts)
    given = counts > 0
    has_v = _given_on_all(given[:, 1], 'velocities')
    has_a = _given_on_all(given[:, 2], 'accelerations')
    if has_a and not has_v:
        raise MessageError('reference has accelerations but no velocities; expected '
                           'velocities wherever accelerations are given (quintic), or '
                           'velocities alone (cubic)')
    if not given[:, 0].all():
        k = int(np.argmin(given[:, 0]))
        raise MessageError(f'reference point {k} has no transforms; expected transforms[0]'
                           f'.translation = x_d')
    # every double sits 8-aligned after the 4-byte header, every int32 4-aligned
    f8 = np.frombuffer(r.data, dtype=r.order + 'f8', count=(r.n - 4) // 8, offset=4)
    u4 = np.frombuffer(r.data, dtype=r.order + 'u4', count=r.n // 4)
    xyz = np.arange(3)

    def vec(col):
        return f8[((offs[:, col] - 4) // 8)[:, None] + xyz].astype(float)

    d = offs[:, 3] // 4
    sec = u4[d].astype(np.int64)
    sec = np.where(sec >= 1 << 31, sec - (1 << 32), sec)
    t = sec.astype(float) + 1e-9 * u4[d + 1].astype(float)
    x = vec(0)
    v = vec(1) if has_v else None
    a = vec(2) if has_a else None
    return (None if start == 0 else start), t, x, v, a


def trajectory_from_cdr(data):
    """(start_ns or None for 'now', PointTrajectory) of a serialized MultiDOFJointTrajectory;
    MessageError when malformed (see the module's docstring)."""
    start, t, x, v, a = reference_arrays(data)
    try:
        traj = PointTrajectory(t, x, v, a)
    except ValueError as exc:
        raise MessageError(f'reference refused: {exc}') from None
    return start, traj
