"""The comparison laws (pd, ctc, nn, blf) against independent checks: finite differences of
their Lyapunov functions and virtual controls, a closed-form error response, a static
equilibrium, and the energy of a PD loop."""

import numpy as np
import pytest

from ibnlf_ros.core import baselines
from ibnlf_ros.core.baselines import (
    AdaptiveNNLaw,
    ComputedTorque,
    TaskPD,
    log_barrier_terms,
    log_barrier_value,
    make_law,
    quadratic_terms,
)
from ibnlf_ros.core.errors import NonFiniteInputError, ParameterError, ShapeError
from ibnlf_ros.core.kinematics import RRPKinematics
from ibnlf_ros.params.controller import controller_params_from
from sim_plant.dynamics import RRPDynamics
from sim_plant.integrator import rk4_hold

KIN = RRPKinematics()
DYN = RRPDynamics()
KC = np.array([0.25, 1.3, 1.3])
KZ = np.array([5.0, 5.0, 5.0])


def params(**over):
    values = {'effort_limit': [1000.0] * 3, 'nn.nodes': 16, 'nn.centers': 'halton'}
    values.update(over)
    return controller_params_from(values)


def _path(t):
    """A smooth x(t), x_d(t) inside the box, with derivatives: (x, dx, xd, dxd, ddxd)."""
    xd = np.array([0.1 * np.sin(2 * t), -0.9 * np.cos(t), 0.8 * np.sin(1.3 * t)])
    dxd = np.array([0.2 * np.cos(2 * t), 0.9 * np.sin(t), 1.04 * np.cos(1.3 * t)])
    ddxd = np.array([-0.4 * np.sin(2 * t), 0.9 * np.cos(t), -1.352 * np.sin(1.3 * t)])
    x = np.array([0.2 * np.cos(0.7 * t), 0.3 + 0.5 * np.sin(t), -1.1 + 0.2 * t])
    dx = np.array([-0.14 * np.sin(0.7 * t), 0.5 * np.cos(t), 0.2])
    return x, dx, xd, dxd, ddxd


@pytest.mark.parametrize('terms,value', [
    (quadratic_terms, lambda x, xd, kc: 0.5 * (x - xd) ** 2),
    (log_barrier_terms, log_barrier_value)])
@pytest.mark.parametrize('t', [0.3, 1.1, 2.0, 2.9])
def test_lyapunov_derivative_is_phi_times_omega_minus_kz_z(terms, value, t):
    """Along any x(t): d V1/dt = phi (omega - kz z), omega = dx - alpha (central differences
    in t of V1 and of alpha; V1 from its own closed form)."""
    x, dx, xd, dxd, ddxd = _path(t)
    alpha, dalpha, phi = terms(x, dx, xd, dxd, ddxd, KC, KZ)
    h = 1e-5
    v = [value(*_path(t + s)[0:1], _path(t + s)[2], KC) for s in (h, -h)]
    dV = (v[0] - v[1]) / (2 * h)
    omega = dx - alpha
    assert np.allclose(dV, phi * (omega - KZ * (x - xd)), rtol=1e-6, atol=1e-8)
    a = [terms(*_path(t + s), KC, KZ)[0] for s in (h, -h)]
    assert np.allclose((a[0] - a[1]) / (2 * h), dalpha, rtol=1e-6, atol=1e-8)


def test_log_barrier_gradient_by_finite_differences_and_its_barrier():
    rng = np.random.default_rng(3)
    for _ in range(200):
        xd = rng.uniform(-0.95, 0.95, 3) * KC
        x = rng.uniform(-0.999, 0.999, 3) * KC
        _, _, phi = log_barrier_terms(x, 0 * x, xd, 0 * x, 0 * x, KC, KZ)
        h = 1e-7 * KC
        dV = (log_barrier_value(x + h, xd, KC) - log_barrier_value(x - h, xd, KC)) / (2 * h)
        assert np.allclose(dV, phi, rtol=1e-5, atol=1e-7)     # dV1/dz = phi
    assert np.all(log_barrier_value(KC * (1 - 1e-12), 0.3 * KC, KC) / KC ** 2 > 10.0)
    assert np.all(np.isinf(log_barrier_value(KC, 0.3 * KC, KC)))
    assert np.all(log_barrier_value(0.2 * KC, 0.2 * KC, KC) == 0.0)
    # near z = 0 and xd = 0 it is the quadratic z^2 / 2 (the kc^2 scaling)
    z = 1e-4 * KC
    assert np.allclose(log_barrier_value(z, 0.0, KC), 0.5 * z * z, rtol=1e-6)


def test_pd_holds_a_static_equilibrium_exactly():
    """At rest on the reference the PD effort is gravity: the true arm does not move."""
    law = TaskPD(params(), KIN, 1, DYN)
    for x in ([0.21, 0.64, 0.84], [-0.2, -0.5, 0.9], [0.0, 1.0, -0.4]):
        q = KIN.ik(np.array(x))
        tau, d = law.step(q, np.zeros(3), KIN.fk(q), np.zeros(3), np.zeros(3), 0.001)
        assert np.allclose(DYN.acceleration(q, np.zeros(3), tau), 0.0, atol=1e-12)
        assert not d.saturated[0] and np.allclose(d.z, 0.0, atol=1e-15)


def test_pd_energy_never_increases_towards_a_fixed_target():
    """V = dq^T M dq / 2 + z^T Kp z / 2 is a Lyapunov function of PD + gravity (Takegaki-
    Arimoto): dV/dt = -dx^T Kd dx - dq^T F(dq) <= 0; sampled at 0.1 ms it still decreases."""
    p = params()
    law = TaskPD(p, KIN, 1, DYN)
    kp = p.kz * p.kw
    q = KIN.ik(np.array([0.1, 0.5, 0.9]))
    dq = np.array([0.5, -0.3, 0.2])
    xd = np.array([0.15, 0.7, 0.6])
    dt = 1e-4

    def energy(q, dq):
        z = KIN.fk(q) - xd
        return 0.5 * dq @ DYN.inertia(q) @ dq + 0.5 * z @ (kp * z)

    v = [energy(q, dq)]
    for _ in range(3000):
        tau, _ = law.step(q, dq, xd, np.zeros(3), np.zeros(3), dt)
        q, dq = rk4_hold(DYN, q, dq, tau, dt, 1)
        v.append(energy(q, dq))
    v = np.array(v)
    assert np.all(np.diff(v) <= 1e-9 * v[0])
    assert v[-1] < 0.3 * v[0]     # Coulomb friction holds it short of the target


def _qddot_fd(q, dq, ddq, h=1e-4):
    """ddx of x(t) = fk(q + dq t + ddq t^2 / 2) at t = 0, by a central second difference."""
    path = [KIN.fk(q + dq * s + 0.5 * ddq * s * s) for s in (h, 0.0, -h)]
    return (path[0] - 2 * path[1] + path[2]) / (h * h)


def test_computed_torque_gives_the_linear_error_dynamics_on_the_true_model():
    """ddz = -(kz + kw) dz - kz kw z, with ddx measured by finite differences of fk along
    the motion the plant's own forward dynamics produce."""
    p = params()
    dyn = RRPDynamics(payload=np.array([0.0, 0.4]))       # per-run payloads, batch of 2
    law = ComputedTorque(p, KIN, 2, dyn)
    rng = np.random.default_rng(0)
    for _ in range(5):
        x = rng.uniform(-0.8, 0.8, (2, 3)) * KC
        x[:, 1:] += np.sign(x[:, 1:]) * 0.4               # away from the unreachable cylinder
        q = KIN.ik(x)
        dq = rng.normal(0, 0.5, (2, 3))
        xd, dxd, ddxd = (rng.uniform(-0.5, 0.5, (2, 3)) * KC for _ in range(3))
        tau, d = law.step(q, dq, xd, dxd, ddxd, 0.001)
        ddq = dyn.acceleration(q, dq, tau)
        for i in range(2):
            ddx = _qddot_fd(q[i], dq[i], ddq[i])
            z, dz = d.x[i] - xd[i], d.dx[i] - dxd[i]
            want = ddxd[i] - (p.kz + p.kw) * dz - p.kz * p.kw * z
            assert np.allclose(ddx, want, rtol=1e-5, atol=1e-4), (ddx, want)


def test_computed_torque_error_follows_the_closed_form_response():
    """From rest with a step offset, z(t) = z0 (kw e^{-kz t} - kz e^{-kw t}) / (kw - kz)."""
    p = params(kw=[40.0, 10.0, 20.0])
    law = ComputedTorque(p, KIN, 1, DYN)
    xd = np.array([0.1, 0.6, 0.8])
    q = KIN.ik(xd + np.array([0.05, -0.1, 0.08]))
    dq = np.zeros(3)
    z0 = KIN.fk(q) - xd
    dt = 2e-4
    worst = 0.0
    for k in range(1, 1501):
        tau, _ = law.step(q, dq, xd, np.zeros(3), np.zeros(3), dt)
        q, dq = rk4_hold(DYN, q, dq, tau, dt, 1)
        t = k * dt
        kz, kw = p.kz, p.kw
        want = z0 * (kw * np.exp(-kz * t) - kz * np.exp(-kw * t)) / (kw - kz)
        worst = max(worst, float(np.max(np.abs(KIN.fk(q) - xd - want) / np.abs(z0))))
    assert worst < 1e-2      # the zero-order hold over 0.2 ms, against poles up to 40 rad/s


def test_adaptive_laws_are_equations_19_20_with_their_own_phi_and_adapt_by_22():
    p = params(weight_initial=0.01)
    q = KIN.ik(np.array([0.21, 0.64, 0.84]))
    dq = np.array([0.1, -0.2, 0.05])
    xd, dxd, ddxd = np.array([0.2, 0.6, 0.8]), np.array([0, 0.3, -0.2]), np.array([0, -.5, .1])
    for barrier, terms in (('quadratic', quadratic_terms), ('log', log_barrier_terms)):
        law = AdaptiveNNLaw(p, KIN, 1, barrier)
        tau, d = law.step(q, dq, xd, dxd, ddxd, 0.0)
        x, J = KIN.fk(q), KIN.jacobian(q)
        dx = J @ dq
        alpha, dalpha, phi = terms(x, dx, xd, dxd, ddxd, p.kc, p.kz)
        omega = dx - alpha
        S = law.rbf(np.concatenate([x, dx, alpha, dalpha]))
        tau_x = (-p.kw * omega - phi + 0.01 * S.sum()
                 - p.p_hat_initial * np.tanh(omega / p.delta))
        assert np.allclose(tau, J.T @ tau_x, rtol=1e-12)
        W0 = law.state.W.copy()
        law.step(q, dq, xd, dxd, ddxd, 0.004)
        dW = -p.gamma[:, None] * (omega[:, None] * S[None, :] + p.sigma[:, None] * W0[0])
        assert np.allclose(law.state.W[0], W0[0] + 0.004 * dW, rtol=1e-12, atol=1e-15)


def test_a_clipped_command_freezes_adaptation():
    law = AdaptiveNNLaw(params(effort_limit=[1.0, 1.0, 1.0]), KIN, 1, 'log')
    q = KIN.ik(np.array([0.21, 0.64, 0.84]))
    xd = np.array([0.0, -1.0, 0.0])
    _, d = law.step(q, np.zeros(3), xd, np.zeros(3), np.zeros(3), 0.0)
    assert d.saturated[0]
    W0 = law.state.W.copy()
    tau, _ = law.step(q, np.zeros(3), xd, np.zeros(3), np.zeros(3), 0.001)
    assert np.array_equal(law.state.W, W0) and np.all(np.abs(tau) <= 1.0)


def test_blf_outside_the_box_stays_finite_and_pushes_back():
    law = AdaptiveNNLaw(params(), KIN, 1, 'log')
    q = KIN.ik(np.array([0.26, 0.64, 0.84]))              # x1 beyond kc1 = 0.25
    tau, d = law.step(q, np.zeros(3), np.array([0.2, 0.6, 0.8]), np.zeros(3), np.zeros(3), 0)
    assert d.violation[0] and np.all(np.isfinite(tau))
    J = KIN.jacobian(q)
    # the task force the clipped effort realises points back inside along x1
    assert (np.linalg.solve(J.T, tau))[0] < 0.0


def test_laws_batch_like_single_robots():
    p = params(weight_initial=0.02)
    rng = np.random.default_rng(1)
    x = rng.uniform(-0.8, 0.8, (4, 3)) * KC
    x[:, 1:] += np.sign(x[:, 1:]) * 0.4
    q, dq = KIN.ik(x), rng.normal(0, 0.3, (4, 3))
    xd = np.array([0.2, 0.6, 0.8])
    for name in ('blf', 'nn', 'pd', 'ctc'):
        batch = make_law(name, p, KIN, 4, DYN)
        tb = [batch.step(q, dq, xd, np.zeros(3), np.zeros(3), dt)[0] for dt in (0.0, 0.001)]
        for i in range(4):
            one = make_law(name, p, KIN, 1, DYN)
            ts = [one.step(q[i], dq[i], xd, np.zeros(3), np.zeros(3), dt)[0]
                  for dt in (0.0, 0.001)]
            assert np.allclose(ts, [t[i] for t in tb], rtol=1e-12, atol=1e-12), name


def test_bad_inputs_name_the_value_and_what_was_expected():
    with pytest.raises(ParameterError, match=r"law must be one of .*got 'lqr'"):
        make_law('lqr', params())
    with pytest.raises(ParameterError, match='needs the plant model'):
        make_law('ctc', params())
    with pytest.raises(ParameterError, match="barrier must be one of.*got 'tan'"):
        AdaptiveNNLaw(params(), barrier='tan')
    law = make_law('nn', params(), batch=2)
    with pytest.raises(ShapeError, match=r'q must have shape \(3,\) or \(2, 3\), got \(4,\)'):
        law.step(np.zeros(4), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3), 0.0)
    with pytest.raises(NonFiniteInputError, match='dq must be finite'):
        law.step(np.zeros(3), [np.nan, 0, 0], np.zeros(3), np.zeros(3), np.zeros(3), 0.0)
    with pytest.raises(NonFiniteInputError, match="dt must be finite, got inf"):
        law.step(np.ones(3), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3), np.inf)
    assert set(baselines.LAWS) == {'iblf', 'blf', 'nn', 'pd', 'ctc'}
