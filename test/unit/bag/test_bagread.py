"""The fast CDR decoders of the analysis against rosbags' own serialisation (independent)."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from rosbags.typesys import Stores, get_typestore

from ibnlf_ros.bag.reader import (
    decode_commands_batch,
    decode_float64_multi_array,
    decode_vector3_stamped,
    decode_vector3_stamped_batch,
)

TS = get_typestore(Stores.ROS2_JAZZY)
T = TS.types


def vec(sec, nsec, frame, x):
    m = T['geometry_msgs/msg/Vector3Stamped'](
        header=T['std_msgs/msg/Header'](stamp=T['builtin_interfaces/msg/Time'](sec=sec,
                                                                               nanosec=nsec),
                                        frame_id=frame),
        vector=T['geometry_msgs/msg/Vector3'](x=x[0], y=x[1], z=x[2]))
    return bytes(TS.serialize_cdr(m, 'geometry_msgs/msg/Vector3Stamped'))


def cmd(label, data):
    m = T['std_msgs/msg/Float64MultiArray'](
        layout=T['std_msgs/msg/MultiArrayLayout'](
            dim=[T['std_msgs/msg/MultiArrayDimension'](label=label, size=len(data),
                                                        stride=len(data))], data_offset=0),
        data=np.array(data, dtype=float))
    return bytes(TS.serialize_cdr(m, 'std_msgs/msg/Float64MultiArray'))


floats = st.floats(allow_nan=False, width=64)


@settings(max_examples=100, deadline=None)
@given(rows=st.lists(st.tuples(st.integers(0, 2 ** 31 - 1), st.integers(0, 999_999_999),
                               st.text(max_size=12), st.lists(floats, min_size=3, max_size=3)),
                     min_size=1, max_size=30))
def test_vector3_stamped_batch_matches_the_reference_serialisation(rows):
    raws = [vec(s, n, f, x) for s, n, f, x in rows]
    t, v = decode_vector3_stamped_batch(raws)
    for (s, n, _, x), r, ti, vi in zip(rows, raws, t, v):
        assert ti == s * 1_000_000_000 + n and list(vi) == x
        assert decode_vector3_stamped(r) == (ti, *x)


@settings(max_examples=100, deadline=None)
@given(rows=st.lists(st.tuples(st.integers(0, 2 ** 62), st.lists(floats, min_size=3,
                                                                  max_size=3)),
                     min_size=1, max_size=30),
       others=st.lists(st.text(max_size=8), max_size=3))
def test_command_batch_matches_the_reference_serialisation(rows, others):
    raws = [cmd(f'stamp={s}', x) for s, x in rows] + [cmd(o, [1.0, 2.0]) for o in others]
    t, v, rest = decode_commands_batch(raws)
    assert sorted(zip(t.tolist(), map(tuple, v.tolist()))) == \
        sorted((s, tuple(x)) for s, x in rows)
    assert len(rest) == len(others)
    for r in rest:
        labels, data = decode_float64_multi_array(r)
        assert list(data) == [1.0, 2.0]
