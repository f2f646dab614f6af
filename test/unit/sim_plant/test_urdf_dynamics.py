"""The plant from a URDF (Pinocchio ABA) against the hand-written RRP plant, and physics."""

import numpy as np
import pytest

from ibnlf_ros.core.errors import ParameterError
from ibnlf_ros.core.kinematics import read_urdf
from sim_plant.arm import SimulatedArm
from sim_plant.config import PlantConfig
from sim_plant.integrator import rk4_hold
from sim_plant.urdf_dynamics import UrdfDynamics

RRP_URDF = 'package://ibnlf_ros/config/robots/rrp.urdf'
PANDA_URDF = 'package://example-robot-data/robots/panda_description/urdf/panda.urdf'
PANDA_JOINTS = [f'panda_joint{i}' for i in range(1, 8)]
URDF_RRP = {'model': 'urdf', 'robot_description_file': RRP_URDF, 'tip_frame': 'link3',
            'gravity': 9.8}
rng = np.random.default_rng(3)


@pytest.fixture(scope='module')
def panda():
    return UrdfDynamics(read_urdf('', PANDA_URDF), PANDA_JOINTS, 'panda_hand_tcp',
                        friction_scale=0.0)


def _run(values, steps=1000, tau=None):
    arm = SimulatedArm(PlantConfig(values))
    for k in range(steps):
        t = k * 1e-3
        arm.advance(np.array([3.0 * np.sin(2 * t), 5.0 * np.cos(3 * t), 12.0 + np.sin(t)])
                    if tau is None else tau)
    return arm.q, arm.dq


@pytest.mark.parametrize('extra', [{}, {'payload': 0.4, 'payload_step_time': 0.5,
                                        'payload_step_mass': 0.3}])
def test_rrp_urdf_plant_equals_the_hand_written_plant_over_one_second(extra):
    """Same parameters (docs/derivations.md, friction included), same RK4: 1 s apart by < 1e-9."""
    q_rrp, dq_rrp = _run(dict(extra))
    q0 = PlantConfig({}).initial_state()[0].tolist()       # the paper's x(0) through IK
    q_urdf, dq_urdf = _run(dict(URDF_RRP, initial_space='joint', initial_position=q0,
                                **extra))
    assert np.max(np.abs(q_rrp - q_urdf)) < 1e-9
    assert np.max(np.abs(dq_rrp - dq_urdf)) < 1e-9
    assert np.max(np.abs(q_rrp - PlantConfig({}).initial_state()[0])) > 0.1   # it moved


def test_effort_limits_come_from_the_urdf_and_joints_are_checked():
    cfg = PlantConfig({'model': 'urdf', 'robot_description_file': PANDA_URDF,
                       'tip_frame': 'panda_hand_tcp', 'joints': PANDA_JOINTS,
                       'initial_space': 'joint', 'initial_position': [0.0] * 7,
                       'initial_velocity': [0.0] * 7})
    assert cfg.effort_limit.tolist() == [87.0] * 4 + [12.0] * 3
    assert cfg.n == 7 and cfg.initial_state()[0].shape == (7,)
    with pytest.raises(ParameterError, match='effort_limit has 3 entries, expected one per '
                       'joint of the model: 7'):
        PlantConfig({'model': 'urdf', 'robot_description_file': PANDA_URDF,
                     'tip_frame': 'panda_hand_tcp', 'joints': PANDA_JOINTS,
                     'effort_limit': [10.0] * 3})
    with pytest.raises(ParameterError, match='initial_space task needs inverse kinematics'):
        PlantConfig(dict(URDF_RRP)).initial_state()
    with pytest.raises(ParameterError, match=r"joints \['j1'\] are not movable joints"):
        PlantConfig(dict(URDF_RRP, joints=['joint1', 'joint2', 'j1']))


def test_panda_inertia_is_spd_and_mdot_minus_2c_is_skew(panda):
    lo, hi = -2.0 * np.ones(7), 2.0 * np.ones(7)
    h = 1e-6
    for _ in range(10):
        q, dq = rng.uniform(lo, hi), rng.normal(size=7)
        M = panda.inertia(q)
        assert np.allclose(M, M.T) and np.all(np.linalg.eigvalsh(M) > 0)
        Mdot = (panda.inertia(q + h * dq) - panda.inertia(q - h * dq)) / (2 * h)
        S = Mdot - 2 * panda.coriolis(q, dq)
        assert np.allclose(S, -S.T, atol=1e-6)
        # ABA is the linear solve of M qdd = tau - C qd - G
        tau = rng.normal(size=7)
        ref = np.linalg.solve(M, tau - panda.coriolis(q, dq) @ dq - panda.gravity(q))
        assert np.allclose(panda.acceleration(q, dq, tau), ref, atol=1e-9)


def test_gravity_is_the_gradient_of_the_potential(panda):
    h = 1e-6
    q = rng.uniform(-1.0, 1.0, 7)
    fd = [(panda.potential_energy(q + h * e) - panda.potential_energy(q - h * e)) / (2 * h)
          for e in np.eye(7)]
    assert np.allclose(panda.gravity(q), fd, atol=1e-6)


@pytest.mark.parametrize('which', ['panda', 'rrp'])
def test_energy_is_conserved_without_torque_or_friction(panda, which):
    if which == 'panda':
        dyn = panda
        q, dq = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785]), rng.normal(0, 0.5, 7)
    else:
        dyn = UrdfDynamics(read_urdf('', RRP_URDF), ['joint1', 'joint2', 'joint3'], 'link3',
                           gravity=9.8, friction_scale=0.0)
        q, dq = np.array([0.3, 1.2, 0.8]), np.array([1.0, -0.5, 0.3])
    e0 = dyn.energy(q, dq)
    for _ in range(1000):                      # 1 s at 1 ms, 4 RK4 substeps
        q, dq = rk4_hold(dyn, q, dq, np.zeros(dyn.n), 1e-3, 4)
    assert abs(dyn.energy(q, dq) - e0) < 1e-7 * max(1.0, abs(e0))


def test_energy_never_increases_with_friction():
    dyn = UrdfDynamics(read_urdf('', RRP_URDF), ['joint1', 'joint2', 'joint3'], 'link3',
                       gravity=9.8)
    q, dq = np.array([0.3, 1.2, 0.8]), np.array([2.0, -1.5, 0.6])
    e = [dyn.energy(q, dq)]
    for _ in range(300):
        q, dq = rk4_hold(dyn, q, dq, np.zeros(3), 1e-3, 4)
        e.append(dyn.energy(q, dq))
    assert np.all(np.diff(e) <= 1e-9) and e[-1] < e[0]


def test_payload_is_a_point_mass_at_the_tip():
    xml = read_urdf('', RRP_URDF)
    base = UrdfDynamics(xml, ['joint1', 'joint2', 'joint3'], 'link3', gravity=9.8)
    heavy = UrdfDynamics(xml, ['joint1', 'joint2', 'joint3'], 'link3', gravity=9.8,
                         payload=0.5)
    q = np.array([0.0, 1.0, 1.0])
    assert heavy.inertia(q)[2, 2] == pytest.approx(base.inertia(q)[2, 2] + 0.5)
