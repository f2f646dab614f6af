"""RRP kinematics and dynamics cross-checked against independent references."""

import numpy as np
import pytest

from ibnlf_ros.core.errors import UnreachableError
from ibnlf_ros.core.kinematics import RRPKinematics
from sim_plant.dynamics import RRPDynamics, RRPDynamicsParams
from sim_plant.integrator import rk4_hold

rng = np.random.default_rng(42)


def random_q(n):
    return np.stack([rng.uniform(-np.pi, np.pi, n), rng.uniform(0.2, np.pi - 0.2, n),
                     rng.uniform(0.2, 1.5, n)], -1)


def test_jacobian_matches_central_differences_of_fk():
    kin = RRPKinematics()
    h = 1e-6
    for q in random_q(20):
        J = kin.jacobian(q)
        fd = np.stack([(kin.fk(q + h * e) - kin.fk(q - h * e)) / (2 * h) for e in np.eye(3)], 1)
        assert np.allclose(J, fd, atol=1e-8)
        x, J2 = kin.fk_jacobian(q)
        assert np.allclose(x, kin.fk(q)) and np.allclose(J2, J)
        assert np.linalg.det(J) == pytest.approx(-q[2] ** 2 * np.sin(q[1]), rel=1e-10)


def test_ik_inverts_fk_on_random_reachable_points():
    kin = RRPKinematics()
    q = random_q(200)
    x = kin.fk(q)
    assert np.allclose(kin.fk(kin.ik(x)), x, atol=1e-12)
    # on the documented branch (q3 > 0, sin q2 > 0) IK gives back q itself, modulo 2 pi in q1
    qi = kin.ik(x)
    assert np.allclose(np.angle(np.exp(1j * (qi[:, 0] - q[:, 0]))), 0, atol=1e-10)
    assert np.allclose(qi[:, 1:], q[:, 1:], atol=1e-10)


def test_ik_refuses_points_inside_the_unreachable_cylinder():
    with pytest.raises(UnreachableError, match=r'unreachable.*must be > l1\^2 = 0.09'):
        RRPKinematics().ik(np.array([0.0, 0.1, 0.1]))
    with pytest.raises(UnreachableError):
        RRPKinematics().ik(np.zeros(3))    # the paper's origin


def test_inertia_is_symmetric_positive_definite_and_matches_jacobian_form():
    dyn = RRPDynamics()
    kin = RRPKinematics()
    p = RRPDynamicsParams()
    m1, m2, m3 = p.masses
    for q in random_q(30):
        M = dyn.inertia(q)
        assert np.allclose(M, M.T)
        assert np.all(np.linalg.eigvalsh(M) > 0)
        J = kin.jacobian(q)
        ref = m3 * J.T @ J + np.diag([p.l1 ** 2 * (m1 / 4 + m2), m2 * p.l2 ** 2 / 4, 0.0])
        assert np.allclose(M, ref, atol=1e-12)


def test_mdot_minus_2c_is_skew_symmetric():
    dyn = RRPDynamics()
    h = 1e-6
    for q in random_q(30):
        dq = rng.normal(size=3)
        Mdot = (dyn.inertia(q + h * dq) - dyn.inertia(q - h * dq)) / (2 * h)
        N = Mdot - 2 * dyn.coriolis(q, dq)
        assert np.allclose(N, -N.T, atol=1e-7)


def test_gravity_is_the_gradient_of_the_potential():
    dyn = RRPDynamics()
    h = 1e-6
    for q in random_q(10):
        fd = [(dyn.potential_energy(q + h * e) - dyn.potential_energy(q - h * e)) / (2 * h)
              for e in np.eye(3)]
        assert np.allclose(dyn.gravity(q), fd, atol=1e-7)


def test_acceleration_is_the_linear_solve_for_one_arm_and_a_batch():
    dyn = RRPDynamics(payload=np.array([0.0, 0.3]))
    one = RRPDynamics()
    q, dq, tau = random_q(2), rng.normal(size=(2, 3)), rng.normal(size=(2, 3))
    M = dyn.inertia(q)
    rhs = tau - np.einsum('nij,nj->ni', dyn.coriolis(q, dq), dq) - dyn.gravity(q) \
        - dyn.friction(dq)
    ref = np.linalg.solve(M, rhs[..., None])[..., 0]
    assert np.allclose(dyn.acceleration(q, dq, tau), ref, atol=1e-12)
    assert np.allclose(one.acceleration(q[0], dq[0], tau[0]), ref[0], atol=1e-12)


def test_energy_is_conserved_without_torque_or_friction():
    p = RRPDynamicsParams(friction_viscous=0.0, friction_coulomb=0.0)
    dyn = RRPDynamics(p)
    q, dq = np.array([0.3, 1.2, 0.8]), np.array([1.0, -0.5, 0.3])
    e0 = dyn.energy(q, dq)
    for _ in range(2000):                      # 2 s at 1 ms, 4 RK4 substeps
        q, dq = rk4_hold(dyn, q, dq, np.zeros(3), 1e-3, 4)
    assert abs(dyn.energy(q, dq) - e0) < 1e-8 * max(1.0, abs(e0))


def test_energy_never_increases_with_friction():
    dyn = RRPDynamics()
    q, dq = np.array([0.3, 1.2, 0.8]), np.array([2.0, -1.5, 0.6])
    e = [dyn.energy(q, dq)]
    for _ in range(1000):
        q, dq = rk4_hold(dyn, q, dq, np.zeros(3), 1e-3, 4)
        e.append(dyn.energy(q, dq))
    assert np.all(np.diff(e) <= 1e-9)
    assert e[-1] < e[0]


def test_uncertainty_knobs_change_the_model():
    base = RRPDynamics()
    heavy = RRPDynamics(RRPDynamicsParams(payload=0.5))
    q = np.array([0.0, 1.0, 1.0])
    assert heavy.inertia(q)[2, 2] == pytest.approx(base.inertia(q)[2, 2] + 0.5)
    scaled = RRPDynamics(RRPDynamicsParams(friction_scale=2.0))
    assert np.allclose(scaled.friction(np.ones(3)), 2 * base.friction(np.ones(3)))


def test_bad_model_parameters_name_the_field():
    with pytest.raises(ValueError, match='payload must be finite and >= 0, got -1'):
        RRPDynamicsParams(payload=-1.0)
    with pytest.raises(ValueError, match='masses must have length 3'):
        RRPDynamicsParams(masses=[1.0, 2.0])
