"""Property-based tests of the message conversions the nodes rely on: either clean arrays in
the right order come out, or a MessageError that says what is wrong."""

import math

import numpy as np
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
                                         or 'not finite' in text)
        return
    assert len(pos) == len(vel) == len(names)
    assert set(JOINTS) <= set(names)
    for k, j in enumerate(JOINTS):
        i = names.index(j) if names.count(j) == 1 else max(
            i for i, n in enumerate(names) if n == j)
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
