"""The controller's state, one labelled message per sample (docs/topics.md): no ROS here.

``~/controller_state`` is a ``sensor_msgs/msg/JointState`` whose ``header.stamp`` is the
sample's state stamp (exact, in ns), whose ``name`` holds one label per value and whose
``position`` holds the values; ``velocity`` and ``effort`` are empty. The labels are
``<quantity>.<axis>``, the quantity being the name of the old per-quantity topic
(``task_position.x`` is what ``~/task_position`` carried in ``vector.x``), so the two forms
map one to one. ``STATE_TOPICS`` are those older ``geometry_msgs/Vector3Stamped`` topics,
still published when ``state_vector_topics`` is true.

This module also reads the message back from its CDR bytes (vectorised, for 1 kHz bags)
and checks its labels: the analysis, replay and live view share it. ``StateEncoder`` is the
inverse: the controller's drain writes a batch of samples' messages into copies of one
template's bytes and publishes them serialized, with no Python message object per sample.
"""

from __future__ import annotations

import struct

import numpy as np

__all__ = ['STATE_TOPIC', 'STATE_TYPE', 'VECTOR_TYPE', 'STATE_TOPICS', 'STATE_LABELS',
           'AXES', 'StateLayoutError', 'StateEncoder', 'state_template', 'labels_of', 'columns',
           'decode_state_batch', 'decode_state']

STATE_TOPIC = 'controller_state'                   # ~/controller_state
STATE_TYPE = 'sensor_msgs/msg/JointState'
VECTOR_TYPE = 'geometry_msgs/msg/Vector3Stamped'
# old topic -> the StepDiagnostics field it carries (x_ref: the reference sampled)
STATE_TOPICS = {
    'task_position': 'x', 'task_reference': 'x_ref', 'tracking_error': 'z',
    'velocity_error': 'omega', 'task_force': 'tau_x', 'weight_norms': 'weight_norms',
    'robust_gains': 'p_hat', 'barrier_margin': 'barrier_margin',
}
AXES = ('x', 'y', 'z')
STATE_LABELS = tuple(f'{q}.{a}' for q in STATE_TOPICS for a in AXES)


class StateLayoutError(ValueError):
    """A state message whose layout is not the controller's (foreign or damaged)."""


def _label_text(labels) -> str:
    labels = list(labels)
    return repr(labels) if len(labels) <= 6 else \
        f'[{", ".join(map(repr, labels[:6]))}, ... ({len(labels)} labels)]'


def columns(labels, quantities, topic: str = STATE_TOPIC) -> dict[str, np.ndarray]:
    """For each quantity (an old topic name), the column indices of its x, y, z in a message
    with these labels; StateLayoutError naming what is missing."""
    index = {lab: i for i, lab in enumerate(labels)}
    if len(index) != len(labels):
        dup = sorted({lab for lab in labels if list(labels).count(lab) > 1})
        raise StateLayoutError(f'{topic}: the labels repeat {dup}; expected each label once '
                               f'(docs/topics.md: {_label_text(STATE_LABELS)})')
    out, missing = {}, []
    for q in quantities:
        want = [f'{q}.{a}' for a in AXES]
        if all(w in index for w in want):
            out[q] = np.array([index[w] for w in want])
        else:
            missing += [w for w in want if w not in index]
    if missing:
        raise StateLayoutError(f'{topic}: its labels {_label_text(labels)} lack {missing}; '
                               f'expected the labels of docs/topics.md '
                               f'({_label_text(STATE_LABELS)})')
    return out


def _str(buf, pos: int):
    pos = (pos + 3) & ~3
    (n,) = struct.unpack_from('<I', buf, pos)
    if n == 0 or pos + 4 + n > len(buf):
        raise StateLayoutError(f'a string of {n} bytes at byte {pos} of a {len(buf)}-byte '
                               'message')
    return bytes(buf[pos + 4:pos + 3 + n]).decode(), pos + 4 + n


def labels_of(raw: bytes, topic: str = STATE_TOPIC):
    """(stamp_ns, frame_id, labels, offset of the values, count) of one JointState's CDR
    bytes (little-endian), checking that it is what the controller publishes."""
    buf = memoryview(raw)
    try:
        if len(buf) < 4 or buf[1] != 1:
            raise StateLayoutError(f'encapsulation {bytes(buf[:4]).hex() or "(none)"}; '
                                   'expected little-endian CDR (0001....)')
        b = buf[4:]
        sec, nsec = struct.unpack_from('<iI', b, 0)
        frame, p = _str(b, 8)
        p = (p + 3) & ~3
        (n,) = struct.unpack_from('<I', b, p)
        p += 4
        if n > len(b):
            raise StateLayoutError(f'{n} names in {len(b)} bytes')
        labels = []
        for _ in range(n):
            s, p = _str(b, p)
            labels.append(s)
        counts = []
        offsets = []
        for _ in range(3):                                 # position, velocity, effort
            p = (p + 3) & ~3
            (k,) = struct.unpack_from('<I', b, p)
            p += 4
            if k:
                p = (p + 7) & ~7
            offsets.append(p)
            counts.append(k)
            p += 8 * k
            if p > len(b):
                raise StateLayoutError(f'{k} values past the end of the message')
    except (struct.error, UnicodeDecodeError) as exc:
        raise StateLayoutError(f'{topic}: not a sensor_msgs/msg/JointState in CDR '
                               f'({type(exc).__name__}: {exc})') from None
    except StateLayoutError as exc:
        raise StateLayoutError(f'{topic}: not a readable sensor_msgs/msg/JointState: {exc}'
                               ) from None
    if counts[0] != n or counts[1] or counts[2]:
        raise StateLayoutError(f'{topic}: {n} names, {counts[0]} positions, {counts[1]} '
                               f'velocities and {counts[2]} efforts; expected one position '
                               'per name and no velocity or effort (docs/topics.md)')
    return sec * 1_000_000_000 + nsec, frame, labels, 4 + offsets[0], n


def decode_state(raw: bytes, topic: str = STATE_TOPIC):
    """(stamp_ns, labels, values (n,)) of one state message."""
    t, _, labels, off, n = labels_of(raw, topic)
    return t, labels, np.frombuffer(raw, '<f8', n, off).copy()


def decode_state_batch(raws: list, topic: str = STATE_TOPIC):
    """Vectorised ``decode_state`` for messages that share one layout, as a run's do:
    (stamps_ns (m,), labels, values (m, n)), in the order given. Messages of one length whose
    bytes before the values equal the first's share its layout; any other layout in the same
    batch is refused (StateLayoutError naming both), since a run publishes one."""
    m = len(raws)
    if m == 0:
        return np.zeros(0, dtype=np.int64), None, np.zeros((0, 0))
    _, _, labels, off, n = labels_of(raws[0], topic)
    length = len(raws[0])
    t = np.empty(m, dtype=np.int64)
    v = np.empty((m, n))
    by_len: dict[int, list[int]] = {}
    for i, r in enumerate(raws):
        by_len.setdefault(len(r), []).append(i)
    for ln, idx in by_len.items():
        first = raws[idx[0]]
        if ln != length:
            _, _, other, _, _ = labels_of(first, topic)
            if other != labels:
                raise StateLayoutError(f'{topic}: two layouts in one run: labels '
                                       f'{_label_text(labels)}, then {_label_text(other)}; '
                                       'expected one')
            t_, _, v_ = decode_state_batch([raws[i] for i in idx], topic)
            t[idx], v[idx] = t_, v_
            continue
        a = np.frombuffer(b''.join(raws[i] for i in idx), np.uint8).reshape(len(idx), ln)
        # the frame id, the labels and the counts: the same bytes as the first message's
        head = a[:, 12:off]
        same = (head == np.frombuffer(raws[0], np.uint8)[12:off]).all(axis=1)
        if not same.all():
            bad = [idx[j] for j in np.flatnonzero(~same)]
            _, _, other, _, _ = labels_of(raws[bad[0]], topic)
            if other != labels:
                raise StateLayoutError(f'{topic}: two layouts in one run: labels '
                                       f'{_label_text(labels)}, then {_label_text(other)}; '
                                       'expected one')
            for i in bad:                           # another frame id of the same length
                ti, _, vi = decode_state(raws[i], topic)
                t[i], v[i] = ti, vi
        ok = np.array(idx)[same]
        a = a[same]
        sec = a[:, 4:8].copy().view('<i4')[:, 0].astype(np.int64)
        nsec = a[:, 8:12].copy().view('<u4')[:, 0].astype(np.int64)
        t[ok] = sec * 1_000_000_000 + nsec
        v[ok] = a[:, off:off + 8 * n].copy().view('<f8')
    return t, labels, v


INT32 = (-2 ** 31, 2 ** 31 - 1)


def state_template(frame_id: str, labels=STATE_LABELS) -> bytes:
    """The CDR bytes (little-endian, plain CDR, padding zero, no slack after the end) of the
    controller's JointState with these labels, one zero position per label, stamp 0 and
    no velocity or effort: what rosbags' serialiser gives for that message."""
    b = bytearray(b'\x00\x01\x00\x00')

    def align(k: int) -> None:
        b.extend(bytes(-(len(b) - 4) % k))      # CDR aligns from after the 4-byte header

    def u32(v: int) -> None:
        align(4)
        b.extend(struct.pack('<I', v))

    def string(text: str) -> None:
        data = text.encode() + b'\x00'
        u32(len(data))
        b.extend(data)

    b.extend(struct.pack('<iI', 0, 0))            # header.stamp
    string(frame_id)
    u32(len(labels))
    for lab in labels:
        string(lab)
    u32(len(labels))                             # position
    align(8)
    b.extend(bytes(8 * len(labels)))
    u32(0)                                       # velocity
    u32(0)                                       # effort
    return bytes(b)


class StateEncoder:
    """State messages as CDR bytes, many at once: each is a copy of ``state_template``'s
    bytes with the stamp and the values written in. Only those differ between two samples'
    messages, so the bytes are the message's own (test/unit/nodes/test_state_message.py
    holds them to rosbags' serialiser and reads them back with rclpy, rosbags and mcap)."""

    def __init__(self, frame_id: str, topic: str = STATE_TOPIC) -> None:
        template = state_template(frame_id)
        _, frame, labels, off, n = labels_of(template, topic)
        if frame != frame_id or tuple(labels) != STATE_LABELS or n != len(STATE_LABELS):
            raise StateLayoutError(f'{topic}: the template does not read back as written '
                                   f'(frame {frame!r}, {n} labels)')
        self.template = np.frombuffer(template, dtype=np.uint8)
        self.offset, self.count = off, n

    def encode(self, stamps_ns, values) -> np.ndarray:
        """(m, bytes) uint8: row k the message of stamp ``stamps_ns[k]`` [ns] and values
        ``values[k]`` (m, count), in STATE_LABELS' order. A stamp whose seconds do not fit
        header.stamp.sec (int32) raises ValueError, as setting the message's field would."""
        t = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
        v = np.asarray(values, dtype=np.float64).reshape(len(t), self.count)
        sec, nsec = np.divmod(t, 1_000_000_000)
        if t.size and (sec.min() < INT32[0] or sec.max() > INT32[1]):
            bad = int(t[(sec < INT32[0]) | (sec > INT32[1])][0])
            raise ValueError(f'stamp {bad} ns: its seconds do not fit header.stamp.sec '
                             f'(int32, {INT32[0]}..{INT32[1]})')
        out = np.repeat(self.template[None], len(t), axis=0)
        out[:, 4:8] = sec.astype('<i4')[:, None].view(np.uint8)
        out[:, 8:12] = nsec.astype('<u4')[:, None].view(np.uint8)
        out[:, self.offset:self.offset + 8 * self.count] = \
            np.ascontiguousarray(v, dtype='<f8').view(np.uint8)
        return out
