"""~/controller_state as the controller builds it (``fill_state``), serialised by rclpy and
read back by independent readers: rosbags' CDR deserialiser and the mcap_ros2 decoder (from
an MCAP written by our bag writer), then by our own vectorised decoder. The labels, the
layout (values in ``position`` only) and the stamps (to the ns) must survive each."""

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from rclpy.serialization import serialize_message
from rosbags.typesys import Stores, get_typestore

from ibnlf_ros.bag.msgdefs import msgdef
from ibnlf_ros.bag.writer import BagWriter, TopicInfo
from ibnlf_ros.nodes.controller_node import fill_state, state_message
from ibnlf_ros.state_layout import (
    STATE_LABELS,
    STATE_TOPICS,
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
    m = state_message(frame)
    d, xd = diagnostics(seed)
    fill_state(m, t_ns, d, xd)
    return bytes(serialize_message(m)), expected(d, xd)


def test_the_labels_are_the_old_topics_axis_by_axis():
    assert len(STATE_LABELS) == 24 == len(set(STATE_LABELS))
    assert STATE_LABELS[:3] == ('task_position.x', 'task_position.y', 'task_position.z')
    assert {lab.split('.')[0] for lab in STATE_LABELS} == set(STATE_TOPICS)


@pytest.mark.parametrize('t_ns', STAMPS)
def test_rosbags_reads_the_labels_values_and_exact_stamp(t_ns):
    raw, want = published(t_ns, seed=t_ns % 97)
    # rclpy's serialize_message leaves slack after the message (8 bytes here; a DDS sample
    # carries the message's own length); rosbags insists on the exact size, which its own
    # serialisation of the expected message gives
    ref = TS.types[JS](
        header=TS.types['std_msgs/msg/Header'](stamp=TS.types['builtin_interfaces/msg/Time'](
            sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000), frame_id='world'),
        name=list(want), position=np.array(list(want.values())), velocity=np.zeros(0),
        effort=np.zeros(0))
    size = len(TS.serialize_cdr(ref, JS))
    assert len(raw) >= size
    m = TS.deserialize_cdr(raw[:size], JS)
    assert m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec == t_ns
    assert m.header.frame_id == 'world'
    assert tuple(m.name) == STATE_LABELS
    assert m.velocity.size == 0 and m.effort.size == 0
    assert dict(zip(m.name, m.position.tolist())) == want     # the same float64, bit for bit
    # our decoder agrees with rosbags on the same bytes
    t, labels, values = decode_state(raw)
    assert t == t_ns and tuple(labels) == STATE_LABELS
    assert values.tolist() == m.position.tolist()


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
