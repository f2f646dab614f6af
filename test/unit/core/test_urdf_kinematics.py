"""Kinematics from a URDF (Pinocchio) against the hand-written RRP arm and finite differences."""

import numpy as np
import pytest

from ibnlf_ros.core.errors import ParameterError
from ibnlf_ros.core.kinematics import (
    RRPKinematics,
    UrdfKinematics,
    make_kinematics,
    read_urdf,
    resolve_urdf_path,
)

RRP_URDF = 'package://ibnlf_ros/config/robots/rrp.urdf'
PANDA_URDF = 'package://example-robot-data/robots/panda_description/urdf/panda.urdf'
PANDA_JOINTS = [f'panda_joint{i}' for i in range(1, 8)]
rng = np.random.default_rng(13)


@pytest.fixture(scope='module')
def rrp_urdf():
    return UrdfKinematics(read_urdf('', RRP_URDF), 'base_link', 'link3')


@pytest.fixture(scope='module')
def panda():
    return UrdfKinematics(read_urdf('', PANDA_URDF), 'panda_link0', 'panda_hand_tcp',
                          PANDA_JOINTS)


def test_rrp_urdf_equals_the_hand_written_kinematics(rrp_urdf):
    assert rrp_urdf.n == 3 and rrp_urdf.joint_names == ('joint1', 'joint2', 'joint3')
    assert rrp_urdf.revolute.tolist() == [True, True, False]
    ref = RRPKinematics()
    q = np.stack([rng.uniform(-np.pi, np.pi, 200), rng.uniform(-np.pi, np.pi, 200),
                  rng.uniform(-2.0, 2.0, 200)], -1)
    x, J = rrp_urdf.fk_jacobian(q)
    xr, Jr = ref.fk_jacobian(q)
    assert np.max(np.abs(x - xr)) < 1e-12
    assert np.max(np.abs(J - Jr)) < 1e-12
    # one q and a batch agree, and fk / jacobian are the two halves
    assert np.array_equal(rrp_urdf.fk(q[0]), x[0])
    assert np.array_equal(rrp_urdf.jacobian(q[:5].reshape(5, 1, 3))[:, 0], J[:5])


def test_panda_jacobian_matches_central_differences(panda):
    assert panda.n == 7 and panda.joint_names == tuple(PANDA_JOINTS)
    assert panda.model.nq == 7                       # the fingers are locked out
    assert panda.effort_limit.tolist() == [87.0] * 4 + [12.0] * 3
    lo, hi = panda.position_limits
    h = 1e-6
    for _ in range(20):
        q = rng.uniform(lo, hi)
        x, J = panda.fk_jacobian(q)
        fd = np.stack([(panda.fk(q + h * e) - panda.fk(q - h * e)) / (2 * h)
                       for e in np.eye(7)], 1)
        assert J.shape == (3, 7)
        assert np.allclose(J, fd, atol=1e-8)


def test_joint_order_follows_joints_and_the_chain_is_found_by_default(panda):
    xml = read_urdf('', PANDA_URDF)
    rev = UrdfKinematics(xml, 'panda_link0', 'panda_hand_tcp', PANDA_JOINTS[::-1])
    auto = UrdfKinematics(xml, 'panda_link0', 'panda_hand_tcp')
    assert auto.joint_names == tuple(PANDA_JOINTS)   # base to tip, fingers not on the path
    q = rng.uniform(-1.0, 1.0, 7)
    x, J = panda.fk_jacobian(q)
    xr, Jr = rev.fk_jacobian(q[::-1])
    assert np.allclose(x, xr, atol=1e-15) and np.allclose(J, Jr[:, ::-1], atol=1e-15)


def test_a_base_frame_that_moves_with_the_joints(rrp_urdf):
    """x of link3 in link1 does not depend on joint1; J is the derivative all the same."""
    k = UrdfKinematics(read_urdf('', RRP_URDF), 'link1', 'link3',
                       ['joint1', 'joint2', 'joint3'])
    h = 1e-6
    for _ in range(10):
        q = rng.uniform(-2.0, 2.0, 3)
        J = k.jacobian(q)
        fd = np.stack([(k.fk(q + h * e) - k.fk(q - h * e)) / (2 * h) for e in np.eye(3)], 1)
        assert np.allclose(J, fd, atol=1e-8)
        assert np.allclose(J[:, 0], 0.0, atol=1e-12)


def test_bad_models_name_what_is_wrong():
    xml = read_urdf('', RRP_URDF)
    with pytest.raises(ParameterError, match="frame 'tool0' is not in the URDF"):
        UrdfKinematics(xml, 'base_link', 'tool0')
    with pytest.raises(ParameterError, match=r"joints \['elbow'\] are not movable joints"):
        UrdfKinematics(xml, 'base_link', 'link3', ['joint1', 'elbow'])
    with pytest.raises(ParameterError, match='not a URDF'):
        UrdfKinematics('<robot', 'base_link', 'link3')
    with pytest.raises(ParameterError, match='needs base_frame and tip_frame'):
        make_kinematics('urdf', robot_description=xml)
    with pytest.raises(ParameterError, match='robot_description .* or robot_description_file'):
        make_kinematics('urdf', base_frame='a', tip_frame='b')
    with pytest.raises(ParameterError, match='cannot find'):
        resolve_urdf_path('package://no_such_package/robot.urdf')
    # example-robot-data is no rosdep key (not released into Jazzy): the error says how to get it
    with pytest.raises(ParameterError, match='pip install example-robot-data'):
        resolve_urdf_path('package://example-robot-data/robots/no_such_robot.urdf')
    with pytest.raises(ParameterError, match='robot must be one of'):
        make_kinematics('scara')


def test_the_urdf_as_a_string_parameter_as_ros2_control_takes_it():
    from ibnlf_ros.params.controller import kinematics_from
    xml = read_urdf('', RRP_URDF)
    k = kinematics_from({'robot': 'urdf', 'robot_description': xml, 'base_frame': 'base_link',
                         'tip_frame': 'link3', 'joints': []})
    assert k.joint_names == ('joint1', 'joint2', 'joint3')
    q = np.array([0.3, 1.1, 0.7])
    assert np.allclose(k.fk(q), RRPKinematics().fk(q), atol=1e-15)
