"""The raw reference intake (ibnlf_ros/nodes/cdr.py) against rclpy's own serializer and the
message path (``trajectory_from_msg``): the two decodes check each other on many messages,
and hostile bytes get a MessageError, never another exception."""

import math
import struct

import numpy as np
import pytest
from geometry_msgs.msg import Transform, Twist
from hypothesis import given, settings
from hypothesis import strategies as st
from rclpy.serialization import deserialize_message, serialize_message
from trajectory_msgs.msg import MultiDOFJointTrajectory, MultiDOFJointTrajectoryPoint

from ibnlf_ros.nodes import cdr
from ibnlf_ros.nodes.conversions import MessageError, trajectory_from_msg, trajectory_to_msg


def _outcome(fn, arg):
    try:
        return fn(arg)
    except MessageError as exc:
        return str(exc)


def assert_same(msg, data=None):
    """The raw decode of ``data`` (default: rclpy's bytes of msg) equals the message path
    exactly: the same error text, or the same start and the same arrays bit for bit."""
    data = serialize_message(msg) if data is None else data
    want, got = _outcome(trajectory_from_msg, msg), _outcome(cdr.trajectory_from_cdr, data)
    if isinstance(want, str):
        assert got == want
        return want
    assert not isinstance(got, str), got
    (s0, a), (s1, b) = want, got
    assert s0 == s1 and a.degree == b.degree
    for name in ('t', 'x', 'v', 'a'):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype == np.float64 and x.shape == y.shape
        assert x.tobytes() == y.tobytes(), name            # bit for bit
    if a.t.size > 1:
        assert a._coef.tobytes() == b._coef.tobytes()
    assert a.peak.tobytes() == b.peak.tobytes()
    return None


def _transform(rng):
    tr = Transform()
    tr.translation.x, tr.translation.y, tr.translation.z = rng.uniform(-1, 1, 3).tolist()
    tr.rotation.x, tr.rotation.y, tr.rotation.z, tr.rotation.w = rng.uniform(-1, 1, 4).tolist()
    return tr


def _twist(rng):
    tw = Twist()
    tw.linear.x, tw.linear.y, tw.linear.z = rng.uniform(-2, 2, 3).tolist()
    tw.angular.x, tw.angular.y, tw.angular.z = rng.uniform(-2, 2, 3).tolist()
    return tw


def random_msg(rng, n, shape=None, vary=0.0):
    """n points; ``shape`` (transforms, velocities, accelerations) on every point, each count
    redrawn from 0..2 on a point with probability ``vary``."""
    m = MultiDOFJointTrajectory()
    m.header.stamp.sec = int(rng.choice([0, 1, 2**31 - 1, -5, int(rng.integers(0, 2**31))]))
    m.header.stamp.nanosec = int(rng.choice([0, int(rng.integers(0, 10**9))]))
    m.header.frame_id = 'w' * int(rng.integers(0, 9))
    m.joint_names = ['j' * int(rng.integers(0, 7)) for _ in range(int(rng.integers(0, 4)))]
    shape = shape or tuple(int(c) for c in rng.integers(0, 3, 3))
    t = np.cumsum(rng.uniform(1e-3, 0.5, n)) + float(rng.choice([0.0, -0.3]))
    for k in range(n):
        counts = [int(rng.integers(0, 3)) if rng.random() < vary else c for c in shape]
        p = MultiDOFJointTrajectoryPoint()
        p.transforms = [_transform(rng) for _ in range(counts[0])]
        p.velocities = [_twist(rng) for _ in range(counts[1])]
        p.accelerations = [_twist(rng) for _ in range(counts[2])]
        ns = int(round(t[k] * 1e9))
        p.time_from_start.sec, p.time_from_start.nanosec = ns // 10**9, ns % 10**9
        m.points.append(p)
    return m


# -- an independent encoder, for both byte orders --------------------------------------------

class _Enc:
    def __init__(self, order):
        self.o, self.b = order, bytearray(b'\x00\x01\x00\x00' if order == '<' else bytes(4))

    def pad(self, n):
        self.b += b'\xa5' * ((-(len(self.b) - 4)) % n)      # padding is never read

    def put(self, fmt, *v):
        self.pad(struct.calcsize(fmt.lstrip('0123456789')[0]))
        self.b += struct.pack(self.o + fmt, *v)

    def string(self, s):
        raw = s.encode() + b'\x00'
        self.put('I', len(raw))
        self.b += raw


def encode(msg, order='<') -> bytes:
    e = _Enc(order)
    e.put('iI', msg.header.stamp.sec, msg.header.stamp.nanosec)
    e.string(msg.header.frame_id)
    e.put('I', len(msg.joint_names))
    for j in msg.joint_names:
        e.string(j)
    e.put('I', len(msg.points))
    for p in msg.points:
        e.put('I', len(p.transforms))
        for tr in p.transforms:
            e.put('7d', tr.translation.x, tr.translation.y, tr.translation.z, tr.rotation.x,
                  tr.rotation.y, tr.rotation.z, tr.rotation.w)
        for seq in (p.velocities, p.accelerations):
            e.put('I', len(seq))
            for tw in seq:
                e.put('6d', tw.linear.x, tw.linear.y, tw.linear.z, tw.angular.x,
                      tw.angular.y, tw.angular.z)
        e.put('iI', p.time_from_start.sec, p.time_from_start.nanosec)
    return bytes(e.b)


# -- agreement ---------------------------------------------------------------------------------

@settings(max_examples=300, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 12),
       vary=st.sampled_from([0.0, 0.0, 0.15, 1.0]))
def test_raw_decode_equals_the_message_path_on_random_shapes(seed, n, vary):
    rng = np.random.default_rng(seed)
    msg = random_msg(rng, n, vary=vary)
    assert_same(msg)
    assert_same(msg, encode(msg, '>'))                  # big-endian CDR, the same result
    assert encode(msg) == bytes(encode(msg))
    # the encoder is rclpy's layout: rclpy reads its bytes back as the same message
    assert deserialize_message(encode(msg), MultiDOFJointTrajectory) == msg


@pytest.mark.parametrize('shape', [(1, 1, 1), (1, 1, 0), (1, 0, 0), (2, 1, 1), (1, 2, 2),
                                   (2, 0, 0), (1, 0, 1)])
@pytest.mark.parametrize('n', [1, 2, 3, 50])
def test_uniform_shapes_take_the_stride_and_agree(shape, n):
    rng = np.random.default_rng(n * 31 + sum(shape))
    assert_same(random_msg(rng, n, shape))


def test_long_references_agree_bit_for_bit():
    t = np.arange(3001) * 0.01
    x = np.c_[0.2 + 0 * t, 0.7 + 0.1 * np.sin(t), 0.8 + 0.1 * np.cos(t)]
    msg = trajectory_to_msg(1_700_000_000_123_456_789, t, x, np.gradient(x, axis=0),
                            np.zeros_like(x))
    assert assert_same(msg) is None
    assert assert_same(msg, encode(msg, '>')) is None


def test_a_point_that_differs_late_leaves_the_stride_and_is_found():
    rng = np.random.default_rng(7)
    msg = random_msg(rng, 40, (1, 1, 1))
    msg.points[37].velocities = []
    assert 'point 37 has no velocities while point 0 has' in assert_same(msg)
    msg = random_msg(rng, 40, (1, 1, 1))
    msg.points[25].transforms = [msg.points[25].transforms[0]] * 2    # same x, other stride
    assert assert_same(msg) is None
    msg.points[39].transforms = []
    assert 'reference point 39 has no transforms' in assert_same(msg)


@pytest.mark.parametrize('edit,text', [
    (lambda m: m.points.clear(), 'reference has no points; expected at least one'),
    (lambda m: setattr(m.points[2], 'velocities', []),
     'reference point 2 has no velocities while point 0 has'),
    (lambda m: [setattr(p, 'velocities', []) for p in m.points],
     'reference has accelerations but no velocities'),
    (lambda m: setattr(m.points[1], 'transforms', []), 'reference point 1 has no transforms'),
    (lambda m: setattr(m.points[3].transforms[0].translation, 'y', math.nan),
     'positions must be finite'),
    (lambda m: setattr(m.points[3].velocities[0].linear, 'z', math.inf),
     'velocities must be finite'),
    (lambda m: setattr(m.points[2].time_from_start, 'sec', 0), 'must increase strictly'),
    (lambda m: setattr(m.points[1].velocities[0].linear, 'x', 1.7e308), 'overflows'),
])
def test_refusals_have_the_message_paths_texts(edit, text):
    msg = trajectory_to_msg(0, np.arange(5) * 1.0, np.full((5, 3), 0.1), np.zeros((5, 3)),
                            np.zeros((5, 3)))
    edit(msg)
    got = assert_same(msg)
    assert got is not None and text in got
    assert assert_same(msg, encode(msg, '>')) == got


# -- hostile bytes -------------------------------------------------------------------------------

def _raw_error(data) -> str:
    with pytest.raises(MessageError) as exc:
        cdr.trajectory_from_cdr(data)
    return str(exc.value)


def test_every_truncation_is_refused_with_the_byte_it_stopped_at():
    msg = random_msg(np.random.default_rng(3), 4, (1, 1, 1))
    data = serialize_message(msg)
    for n in range(len(data)):
        text = _raw_error(data[:n])
        assert 'malformed CDR at byte' in text and 'MultiDOFJointTrajectory' in text, (n, text)


def _u32_at(data: bytes, offset: int, value: int, order='<') -> bytes:
    return data[:offset] + struct.pack(order + 'I', value) + data[offset + 4:]


def test_huge_sequence_lengths_are_refused_before_any_allocation():
    msg = random_msg(np.random.default_rng(4), 3, (1, 1, 1))
    msg.header.frame_id, msg.joint_names = 'abc', ['e']   # frame_id 4 bytes with its NUL
    data = serialize_message(msg)
    # offsets: 4 header, 8 stamp, 4+4 frame_id, 4+4+(2, padded) joint_names... count at 20
    for off, what in ((12, 'header.frame_id'), (20, 'joint_names'), (32, 'points'),
                      (36, 'points[0].transforms')):
        for value in (2**32 - 1, 2**31, 10**6):
            text = _raw_error(_u32_at(data, off, value))
            assert f'{what} declares {value} elements' in text, (off, text)
            assert f'at byte {off}' in text


def test_big_endian_and_unknown_encapsulations():
    msg = random_msg(np.random.default_rng(5), 3, (1, 1, 0))
    assert assert_same(msg, encode(msg, '>')) is None
    le = serialize_message(msg)
    text = _raw_error(b'\x00\x07' + le[2:])
    assert 'encapsulation 00 07 is not plain CDR' in text
    assert 'at least' not in _raw_error(b'\x00')
    assert 'expected the serialized message as bytes' in _raw_error(msg)


@settings(max_examples=300, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), flips=st.integers(1, 4))
def test_corrupted_bytes_give_a_refusal_or_what_rclpy_reads(seed, flips):
    """Random bytes changed: a MessageError (never another exception, never a hang), or the
    same result as the message path on what rclpy deserializes from the same bytes."""
    rng = np.random.default_rng(seed)
    msg = random_msg(rng, int(rng.integers(1, 6)), vary=float(rng.choice([0.0, 0.3])))
    data = bytearray(serialize_message(msg))
    for _ in range(flips):
        data[int(rng.integers(4, len(data)))] = int(rng.integers(0, 256))
    data = bytes(data)
    try:
        got = cdr.trajectory_from_cdr(data)
    except MessageError:
        return
    try:
        back = deserialize_message(data, MultiDOFJointTrajectory)
    except Exception:   # noqa: BLE001 - rclpy refuses too (e.g. a name that is not UTF-8)
        return
    want = _outcome(trajectory_from_msg, back)
    if isinstance(want, str):
        pytest.fail(f'raw decode accepted what the message path refuses: {want}')
    assert got[0] == want[0] and got[1].x.tobytes() == want[1].x.tobytes()
    assert got[1].t.tobytes() == want[1].t.tobytes()


def test_odd_string_lengths_keep_the_alignment():
    rng = np.random.default_rng(6)
    for f in range(0, 9):
        for names in ([], ['a'], ['ab', 'abc'], ['abcdefg'] * 3, ['x', 'yy', 'zzz', 'w']):
            msg = random_msg(rng, 3, (1, 1, 1))
            msg.header.frame_id, msg.joint_names = 'f' * f, names
            assert assert_same(msg) is None
            assert assert_same(msg, encode(msg, '>')) is None
