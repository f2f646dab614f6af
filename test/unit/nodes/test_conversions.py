"""Property-based tests of the message conversions the nodes rely on: either clean arrays in
the right order come out, or a MessageError that says what is wrong."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from sensor_msgs.msg import JointState

from ibnlf_ros.core.reference import PointTrajectory
from ibnlf_ros.nodes.conversions import (
    MessageError,
    command_msg,
    command_stamp,
    joint_state_arrays,
    ns_to_time,
    stamp_ns,
    trajectory_from_msg,
    trajectory_to_msg,
)

JOINTS = ['joint1', 'joint2', 'joint3']
any_float = st.floats(allow_nan=True, allow_infinity=True, width=64)
names = st.lists(st.sampled_from(JOINTS + ['gripper', 'joint4', '']), max_size=6)


@settings(max_examples=400, deadline=None)
@given(names=names, pos=st.lists(any_float, max_size=6), vel=st.lists(any_float, max_size=6),
       sec=st.integers(0, 2 ** 31 - 1), nsec=st.integers(0, 999_999_999))
def test_joint_state_gives_arrays_by_name_or_a_reason(names, pos, vel, sec, nsec):
    m = JointState(name=names, position=pos, velocity=vel)
    m.header.stamp.sec, m.header.stamp.nanosec = sec, nsec
    try:
        q, dq, t = joint_state_arrays(m, JOINTS)
    except MessageError as exc:
        text = str(exc)
        assert 'JointState' in text and ('lengths' in text or 'lacks joints' in text
                                         or 'not finite' in text or 'more than once' in text)
        return
    assert len(pos) == len(vel) == len(names) == len(set(names))
    assert set(JOINTS) <= set(names)
    for k, j in enumerate(JOINTS):
        i = names.index(j)
        assert q[k] == pos[i] and dq[k] == vel[i]
    assert np.isfinite(q).all() and np.isfinite(dq).all()
    assert t == sec * 1_000_000_000 + nsec


@settings(max_examples=200, deadline=None)
@given(ns=st.integers(0, 2 ** 62))
def test_stamps_round_trip(ns):
    assert stamp_ns(ns_to_time(ns)) == ns


@settings(max_examples=200, deadline=None)
@given(data=st.lists(st.floats(-1e3, 1e3), min_size=3, max_size=3),
       stamp=st.one_of(st.none(), st.integers(0, 2 ** 62)))
def test_command_carries_the_answered_stamp(data, stamp):
    m = command_msg(np.array(data), stamp)
    assert list(m.data) == data and command_stamp(m) == stamp


pts = st.integers(1, 6)


@settings(max_examples=200, deadline=None)
@given(n=pts, seed=st.integers(0, 10 ** 6), start=st.integers(0, 10 ** 12),
       bad=st.sampled_from(['none', 'nan', 'order']))
def test_trajectories_round_trip_or_are_refused(n, seed, start, bad):
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.uniform(0.01, 1.0, n)) - 0.01
    x, v, a = (rng.uniform(-1, 1, (n, 3)) for _ in range(3))
    if bad == 'nan':
        x[rng.integers(n), rng.integers(3)] = math.nan
    if bad == 'order' and n > 1:
        t[-1] = t[0]
    msg = trajectory_to_msg(start, t, x, v, a)
    try:
        s, traj = trajectory_from_msg(msg)
    except MessageError as exc:
        assert bad != 'none' and 'reference refused' in str(exc)
        return
    assert bad == 'none' or (bad == 'order' and n == 1)
    assert s == (None if start == 0 else start)
    assert isinstance(traj, PointTrajectory) and traj.degree == 5
    xs, vs, accs = traj.sample(traj.t)
    assert np.allclose(xs, x, atol=1e-12)
    if n > 1:                    # a single point is a set-point: held with zero velocity
        assert np.allclose(vs, v, atol=1e-9) and np.allclose(accs, a, atol=1e-6)
    else:
        assert np.all(vs == 0.0)


def _state(names):
    m = JointState(name=names, position=[0.1 * k for k in range(len(names))],
                   velocity=[0.0] * len(names))
    m.header.stamp.sec = 1
    return m


@pytest.mark.parametrize('names,dup', [
    (['joint1', 'joint2', 'joint3', 'joint2'], r"\['joint2'\]"),
    (['joint3', 'joint1', 'joint3', 'joint1', 'joint2'], r"\['joint1', 'joint3'\]"),
    (['joint1', 'joint2', 'joint3', 'gripper', 'gripper'], r"\['gripper'\]"),
])
def test_joint_state_naming_a_joint_twice_is_refused_with_the_names(names, dup):
    with pytest.raises(MessageError, match=rf'JointState names joints {dup} more than once: '
                                           rf'got names .*expected each name once'):
        joint_state_arrays(_state(names), JOINTS)


def _msg(n=4, **drop):
    """A valid quintic reference of n points; ``drop={'velocities': [2]}`` removes that
    field from those points."""
    t = np.arange(n) * 0.1
    x = np.zeros((n, 3)) + [0.1, 0.2, 0.3]
    msg = trajectory_to_msg(0, t, x, np.zeros((n, 3)), np.zeros((n, 3)))
    for field, idx in drop.items():
        for k in idx:
            setattr(msg.points[k], field, [])
    return msg


@pytest.mark.parametrize('drop,msg', [
    ({'velocities': [2]}, 'reference point 2 has no velocities while point 0 has; expected '
                          'velocities on every point or on none'),
    ({'velocities': [0, 1, 3]}, 'reference point 0 has no velocities while point 2 has'),
    ({'accelerations': [3]}, 'reference point 3 has no accelerations while point 0 has; '
                             'expected accelerations on every point or on none'),
    ({'velocities': [0, 1, 2, 3]}, 'reference has accelerations but no velocities'),
])
def test_reference_with_derivatives_on_some_points_only_is_refused(drop, msg):
    with pytest.raises(MessageError, match=msg):
        trajectory_from_msg(_msg(**drop))


@pytest.mark.parametrize('drop,degree', [
    ({}, 5), ({'accelerations': [0, 1, 2, 3]}, 3),
    ({'accelerations': [0, 1, 2, 3], 'velocities': [0, 1, 2, 3]}, 1),
])
def test_reference_interpolation_follows_the_fields_given_on_every_point(drop, degree):
    assert trajectory_from_msg(_msg(**drop))[1].degree == degree


def test_reference_point_without_a_transform_is_refused():
    m = _msg()
    m.points[1].transforms = []
    with pytest.raises(MessageError, match='reference point 1 has no transforms'):
        trajectory_from_msg(m)
