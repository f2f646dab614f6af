"""~/controller_state as the controller publishes it: bytes written by ``StateEncoder`` into
copies of one template (``state_values`` of a sample), held to rosbags' serialiser byte for
byte and to the message rclpy builds, and read back by independent readers: rclpy's and
rosbags' CDR deserialisers and the mcap_ros2 decoder (from an MCAP written by our bag
writer), then by our own vectorised decoder. The labels, the layout (values in ``position``
only) and the stamps (to the ns) must survive each."""

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from rclpy.serialization import deserialize_message
from rosbags.typesys import Stores, get_typestore

from ibnlf_ros.bag.msgdefs import msgdef
from ibnlf_ros.bag.writer import BagWriter, TopicInfo
from ibnlf_ros.nodes.controller_node import state_values
from ibnlf_ros.state_layout import (
    STATE_LABELS,
    STATE_TOPICS,
    StateEncoder,
    StateLayoutError,
    columns,
    decode_state,
    decode_state_batch,
)

JS = 'sensor_msgs/msg/JointState'
TS = get_typestore(Stores.ROS2_JAZZY)
# stamps at the edges: zero, the last ns of a second, a wall-clock time in 2026
STAMPS = [0, 999_999_999, 1_000_000_000, 1_797_000_000_123_456_789, 2_147_483_647_999_999_999]


def diagnostics(seed: int):
    """A StepDiagnostics-like sample: every field (1, 3), distinct values."""
    rng = np.random.default_rng(seed)
    d = SimpleNamespace(**{f: rng.standard_normal((1, 3)) for f in STATE_TOPICS.values()
                           if f != 'x_ref'})
    return d, rng.standard_normal(3)


def expected(d, xd) -> dict:
    """label -> value, from the fields themselves (the old topics' vector.x/y/z)."""
    out = {}
    for topic, f in STATE_TOPICS.items():
        v = xd if f == 'x_ref' else getattr(d, f)[0]
        for i, ax in enumerate('xyz'):
            out[f'{topic}.{ax}'] = float(v[i])
    return out


def published(t_ns: int, seed: int, frame: str = 'world') -> tuple[bytes, dict]:
    d, xd = diagnostics(seed)
    raw = StateEncoder(frame).encode([t_ns], state_values(d, xd)[None])[0].tobytes()
    return raw, expected(d, xd)


def rosbags_message(t_ns: int, want: dict, frame: str = 'world'):
    return TS.types[JS](
        header=TS.types['std_msgs/msg/Header'](stamp=TS.types['builtin_interfaces/msg/Time'](
            sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000), frame_id=frame),
        name=list(want), position=np.array(list(want.values())), velocity=np.zeros(0),
        effort=np.zeros(0))


def test_the_labels_are_the_old_topics_axis_by_axis():
    assert len(STATE_LABELS) == 24 == len(set(STATE_LABELS))
    assert STATE_LABELS[:3] == ('task_position.x', 'task_position.y', 'task_position.z')
    assert {lab.split('.')[0] for lab in STATE_LABELS} == set(STATE_TOPICS)


@pytest.mark.parametrize('t_ns', STAMPS)
def test_rosbags_reads_the_labels_values_and_exact_stamp(t_ns):
    raw, want = published(t_ns, seed=t_ns % 97)
    # the bytes are exactly rosbags' serialisation of the expected message (padding zero,
    # nothing after the end), so any CDR reader takes them
    assert raw == bytes(TS.serialize_cdr(rosbags_message(t_ns, want), JS))
    m = TS.deserialize_cdr(raw, JS)
    assert m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec == t_ns
    assert m.header.frame_id == 'world'
    assert tuple(m.name) == STATE_LABELS
    assert m.velocity.size == 0 and m.effort.size == 0
    assert dict(zip(m.name, m.position.tolist())) == want     # the same float64, bit for bit
    # our decoder agrees with rosbags on the same bytes
    t, labels, values = decode_state(raw)
    assert t == t_ns and tuple(labels) == STATE_LABELS
    assert values.tolist() == m.position.tolist()


@pytest.mark.parametrize('frame', ['world', 'panda_link0', '', 'bras_é'])
def test_rclpy_reads_back_the_message_the_controller_used_to_build(frame):
    """rclpy's own deserialiser gives the JointState that the node built and published
    before it published bytes: the frame, the labels, the values and the stamp."""
    from sensor_msgs.msg import JointState
    enc = StateEncoder(frame)
    rng = np.random.default_rng(7)
    values = rng.standard_normal((len(STAMPS), 24))
    values[0, 5] = np.nan                                     # the bits of any double
    for raw, t_ns, v in zip(enc.encode(STAMPS, values), STAMPS, values):
        m = deserialize_message(raw.tobytes(), JointState)
        assert (m.header.stamp.sec, m.header.stamp.nanosec) == divmod(t_ns, 1_000_000_000)
        assert m.header.frame_id == frame and list(m.name) == list(STATE_LABELS)
        assert np.array(m.position).tobytes() == v.tobytes()
        assert list(m.velocity) == [] and list(m.effort) == []


def test_a_stamp_beyond_int32_seconds_is_refused_naming_it():
    enc = StateEncoder('world')
    with pytest.raises(ValueError, match=r'stamp 2147483648000000000 ns: its seconds do not '
                       r'fit header.stamp.sec \(int32'):
        enc.encode([0, 2 ** 31 * 1_000_000_000], np.zeros((2, 24)))
    with pytest.raises(ValueError, match='stamp -2147483649000000000 ns'):
        enc.encode([-(2 ** 31 + 1) * 1_000_000_000], np.zeros((1, 24)))


def test_the_mcap_reader_decodes_a_bag_of_them(tmp_path: Path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    topic = '/ibnlf_controller/controller_state'
    bag = BagWriter(tmp_path / 'b').open()
    bag.add_topic(TopicInfo(topic, JS, msgdef(JS)))
    sent = []
    for k, t_ns in enumerate(STAMPS):
        raw, want = published(t_ns, seed=k, frame='panda_link0' if k % 2 else 'world')
        bag.write(topic, raw, 1_797_000_000_000_000_000 + k)
        sent.append((t_ns, want, raw))
    bag.close()
    got = []
    with open(tmp_path / 'b' / 'b_0.mcap', 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, _, message, m in reader.iter_decoded_messages():
            assert schema.name == JS
            got.append((m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec,
                        dict(zip(m.name, m.position)), bytes(message.data)))
            assert list(m.velocity) == [] and list(m.effort) == []
    assert [(t, w) for t, w, _ in got] == [(t, w) for t, w, _ in sent]
    # the vectorised decoder over the same bytes: two frame ids, so two lengths
    t, labels, v = decode_state_batch([r for _, _, r in got])
    assert t.tolist() == STAMPS and tuple(labels) == STATE_LABELS
    assert v.tolist() == [[w[lab] for lab in STATE_LABELS] for _, w, _ in sent]


def test_a_batch_of_one_layout_decodes_like_one_by_one():
    raws = [published(1_000_000 * k, seed=k)[0] for k in range(200)]
    t, labels, v = decode_state_batch(raws)
    for k, raw in enumerate(raws):
        tk, lk, vk = decode_state(raw)
        assert t[k] == tk and lk == labels and v[k].tolist() == vk.tolist()


def test_damaged_or_foreign_messages_are_refused_naming_what_was_seen():
    raw, _ = published(5, seed=1)
    with pytest.raises(StateLayoutError, match='expected little-endian CDR'):
        decode_state(b'\x00\x00' + raw[2:])
    with pytest.raises(StateLayoutError, match='not a readable sensor_msgs/msg/JointState'):
        decode_state(raw[:120])
    with pytest.raises(StateLayoutError, match=r"lack \['robust_gains.x'"):
        columns([lab for lab in STATE_LABELS if not lab.startswith('robust')],
                STATE_TOPICS, '/c')
    with pytest.raises(StateLayoutError, match=r"repeat \['task_position.x'\]"):
        columns(list(STATE_LABELS) + ['task_position.x'], ['task_position'])
    other = TS.serialize_cdr(TS.types[JS](
        header=TS.types['std_msgs/msg/Header'](
            stamp=TS.types['builtin_interfaces/msg/Time'](sec=0, nanosec=0), frame_id='w'),
        name=['a', 'b'], position=np.zeros(2), velocity=np.zeros(0), effort=np.zeros(0)), JS)
    with pytest.raises(StateLayoutError, match=r"two layouts in one run: labels \[.*\], "
                       r"then \['a', 'b'\]"):
        decode_state_batch([raw, bytes(other)])
