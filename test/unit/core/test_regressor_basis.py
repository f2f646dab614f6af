"""The rigid-body regressor basis (nn.basis: regressor, issue 18's warm start).

Independent checks: its J_dot against finite differences of the Jacobian, its exact
representation of the plant's task-space function by least squares (the residual reported),
with weights fitted in one region of the box holding in another (the weights are the arm's,
not a path's), its derivatives in alpha_dot and alpha against finite differences, the
controller's one-robot and batched paths, and the refusal of a model it is not derived for.
"""

from __future__ import annotations

import numpy as np
import pytest
from batch_check import one_equals_batched

from ibnlf_ros.core.errors import ParameterError
from ibnlf_ros.core.kinematics import RRPKinematics
from ibnlf_ros.core.rbf import RBFParams, make_basis
from ibnlf_ros.core.regressor import REGRESSOR_FACTORS, RegressorBasis, rrp_jacobian_dot
from ibnlf_ros.params.controller import controller_params_from
from sim_plant.dynamics import RRPDynamics
from sim_plant.task_space import task_space_matrices

KIN = RRPKinematics()
DYN = RRPDynamics()
EPS_C = 0.01                     # the plant's Coulomb width (docs/derivations.md)


def _basis(**kw) -> RegressorBasis:
    return make_basis(RBFParams(basis='regressor', **kw), 3, KIN)


def _states(rng, n, low=(-0.25, -1.3, -1.3), high=(0.25, 1.3, 1.3)):
    """Random states of the box off the singular cylinder (sqrt(x2^2 + x3^2) >= 0.5 m)."""
    xs = []
    while len(xs) < n:
        x = rng.uniform(low, high)
        if np.hypot(x[1], x[2]) >= 0.5:
            xs.append(x)
    x = np.array(xs)
    q = KIN.ik(x)
    J = KIN.jacobian(q)
    dx = rng.uniform(-3.0, 3.0, (n, 3))
    alpha = dx + rng.normal(0.0, 0.5, (n, 3))
    dalpha = rng.uniform(-10.0, 10.0, (n, 3))
    dq = np.linalg.solve(J, dx[..., None])[..., 0]
    return x, dx, alpha, dalpha, q, dq, J


def _tip_factorisation(q, dq):
    """The plant's M split as m3 J^T J + D (D constant, checked) and the Coriolis matrix
    C' = m3 J^T J_dot of that split (J_dot by a central difference, independent of the
    basis's analytic one)."""
    J = KIN.jacobian(q)
    h = 1e-6
    Jd = (KIN.jacobian(q + h * dq) - KIN.jacobian(q - h * dq)) / (2 * h)
    m3 = float(DYN.m3)
    D = DYN.inertia(q) - m3 * np.swapaxes(J, -1, -2) @ J
    return m3, D, m3 * np.swapaxes(J, -1, -2) @ Jd, Jd


def test_jacobian_dot_against_finite_differences():
    rng = np.random.default_rng(0)
    *_, q, dq, _ = _states(rng, 200)
    h = 1e-6
    fd = (KIN.jacobian(q + h * dq) - KIN.jacobian(q - h * dq)) / (2 * h)
    np.testing.assert_allclose(rrp_jacobian_dot(q, dq, KIN.l1), fd, rtol=0, atol=1e-8)


def test_plant_inertia_is_a_tip_mass_plus_constant_joint_inertias():
    """What the regressor is derived from: M(q) - m3 J^T J is the same matrix everywhere, and
    C' = m3 J^T J_dot gives the plant's Coriolis vector C(q, dq) dq."""
    rng = np.random.default_rng(1)
    *_, q, dq, _ = _states(rng, 100)
    m3, D, Cp, _ = _tip_factorisation(q, dq)
    np.testing.assert_allclose(D, np.broadcast_to(D[0], D.shape), rtol=0, atol=1e-12)
    np.testing.assert_allclose((Cp @ dq[..., None])[..., 0],
                               (DYN.coriolis(q, dq) @ dq[..., None])[..., 0], atol=1e-7)


def _fit(S, F):
    W = np.linalg.lstsq(S, F, rcond=None)[0]
    return W, np.sqrt(np.mean((S @ W - F) ** 2) / np.mean(F ** 2))


def test_basis_represents_the_issue_function_exactly():
    """The issue's (21), C_x dx + G_x + M_x dalpha + F_x (the plant's own C_x, alpha = dx), by
    least squares over 3000 states of the box; with eps_f = eps_c the residual is rounding
    (measured 2e-11 relative); fitted weights hold on 1000 fresh states."""
    rng = np.random.default_rng(2)
    b = _basis(velocity_scale=3.0, acceleration_scale=10.0, friction_width=EPS_C)

    def data(n):
        x, dx, _, dalpha, q, dq, J = _states(rng, n)
        Mx, Cx, Gx, Fx = task_space_matrices(DYN, KIN, q, dq)
        F = (Mx @ dalpha[..., None])[..., 0] + (Cx @ dx[..., None])[..., 0] + Gx + Fx
        return b(np.concatenate([x, dx, dx, dalpha], -1), dq, q, J), F

    S, F = data(3000)
    W, rel = _fit(S, F)
    St, Ft = data(1000)
    test_rel = np.sqrt(np.mean((St @ W - Ft) ** 2) / np.mean(Ft ** 2))
    print(f'regressor fit of (21): relative RMS residual {rel:.2e} (fresh {test_rel:.2e})')
    assert rel < 1e-8 and test_rel < 1e-8
    # the Coulomb shape the controller does not know: a wider tanh leaves a few per cent
    b2 = _basis(velocity_scale=3.0, acceleration_scale=10.0, friction_width=0.02)
    x, dx, _, dalpha, q, dq, J = _states(rng, 3000)
    Mx, Cx, Gx, Fx = task_space_matrices(DYN, KIN, q, dq)
    F = (Mx @ dalpha[..., None])[..., 0] + (Cx @ dx[..., None])[..., 0] + Gx + Fx
    _, rel2 = _fit(b2(np.concatenate([x, dx, dx, dalpha], -1), dq, q, J), F)
    print(f'with eps_f = 0.02: {rel2:.2e}')
    assert 1e-4 < rel2 < 0.05


def test_basis_represents_F_star_along_the_virtual_control():
    """(R1) of docs/derivations.md: F* = M_x dalpha + C'_x alpha + G_x + F_x for alpha != dx,
    with C'_x of the split M = m3 J^T J + D (Property 2 holds for it: M_x_dot - 2 C'_x is skew,
    by a finite difference of M_x along the motion). Exact by least squares; and weights fitted
    on one half of the box (x3 > 0) hold on the other (x3 < 0): the weights are the arm's."""
    rng = np.random.default_rng(3)
    b = _basis(velocity_scale=3.0, acceleration_scale=10.0, friction_width=EPS_C)

    def data(n, low, high):
        x, dx, alpha, dalpha, q, dq, J = _states(rng, n, low, high)
        m3, D, Cp, Jd = _tip_factorisation(q, dq)
        Ji = np.linalg.inv(J)
        JiT = np.swapaxes(Ji, -1, -2)
        M = DYN.inertia(q)
        Mx = JiT @ M @ Ji
        Cx = JiT @ (Cp - M @ Ji @ Jd) @ Ji
        Gx = (JiT @ DYN.gravity(q)[..., None])[..., 0]
        Fx = (JiT @ DYN.friction(dq)[..., None])[..., 0]
        F = (Mx @ dalpha[..., None])[..., 0] + (Cx @ alpha[..., None])[..., 0] + Gx + Fx
        return b(np.concatenate([x, dx, alpha, dalpha], -1), dq, q, J), F, (q, dq, Mx, Cx)

    S, F, (q, dq, Mx, Cx) = data(2000, (-0.25, -1.3, 0.0), (0.25, 1.3, 1.3))
    W, rel = _fit(S, F)
    St, Ft, _ = data(1000, (-0.25, -1.3, -1.3), (0.25, 1.3, 0.0))
    other = np.sqrt(np.mean((St @ W - Ft) ** 2) / np.mean(Ft ** 2))
    print(f'regressor fit of F*: {rel:.2e}; on the other half of the box {other:.2e}')
    assert rel < 1e-8 and other < 1e-8
    # Property 2 for C'_x: d/dt M_x(q(t)) along dq, central difference
    h = 1e-6

    def Mx_at(qq):
        Ji = np.linalg.inv(KIN.jacobian(qq))
        return np.swapaxes(Ji, -1, -2) @ DYN.inertia(qq) @ Ji
    Mxd = (Mx_at(q + h * dq) - Mx_at(q - h * dq)) / (2 * h)
    N = Mxd - 2 * Cx
    np.testing.assert_allclose(N, -np.swapaxes(N, -1, -2), atol=1e-6 * np.abs(Mxd).max())
    # the ideal weights: axis i's entries of row i, the arm's parameters
    m3 = float(DYN.m3)
    np.testing.assert_allclose(W[:3] / 10.0, m3 * np.eye(3), atol=1e-8)


def test_basis_derivatives_against_finite_differences():
    """S is linear in dalpha: dS/d dalpha_j = [e_j / a_s, 0, vec(J^-T diag(J^-1 e_j)) / a_s,
    0, 0]; and dS/d alpha_k = [0, 0, -vec(J^-T diag(J^-1 J_dot J^-1 e_k)) / a_s, 0, 0]."""
    rng = np.random.default_rng(4)
    b = _basis(velocity_scale=1.5, acceleration_scale=7.0)
    x, dx, alpha, dalpha, q, dq, J = _states(rng, 5)
    Z = np.concatenate([x, dx, alpha, dalpha], -1)
    Ji = np.linalg.inv(J)
    JiT = np.swapaxes(Ji, -1, -2)
    Jd = rrp_jacobian_dot(q, dq, KIN.l1)
    h = 1e-4
    for j in range(3):
        for col, kind in ((9 + j, 'dalpha'), (6 + j, 'alpha')):
            e = np.zeros(12)
            e[col] = h
            d = (b(Z + e, dq, q, J) - b(Z - e, dq, q, J)) / (2 * h)
            want = np.zeros((5, 31))
            ej = np.eye(3)[j]
            if kind == 'dalpha':
                want[:, j] = 1.0 / 7.0
                r = Ji @ ej
            else:
                r = -(Ji @ (Jd @ (Ji @ ej)[..., None]))[..., 0]
            want[:, 4:13] = (JiT * r[:, None, :]).reshape(5, 9) / 7.0
            np.testing.assert_allclose(d, want, atol=1e-8)


def test_one_robot_step_equals_the_batched_step_and_learns():
    p = controller_params_from({'nn.basis': 'regressor', 'nn.velocity_scale': 3.0,
                                'gamma': [2000.0] * 3, 'sigma': [1e-5] * 3})
    many = one_equals_batched(p, seed=8, norms=False)
    assert many.state.W.shape == (3, 3, len(REGRESSOR_FACTORS))


def test_refused_for_a_model_it_is_not_derived_for():
    class Other:
        n = 3
        guards = None
        joint_names = ('a', 'b', 'c')
    with pytest.raises(ParameterError, match='RRP arm'):
        make_basis(RBFParams(basis='regressor'), 3, Other())
    with pytest.raises(ParameterError, match='7 joints'):
        make_basis(RBFParams(basis='regressor'), 7, None)
    with pytest.raises(ValueError, match='needs dq, q and J'):
        _basis()(np.zeros(12), np.zeros(3))


@pytest.mark.parametrize('basis', ['regressor_axes', 'regressor_shared'])
def test_per_axis_bases_represent_F_star_with_one_parameter_vector(basis):
    """S_i per axis (row i of J^-T Y): F*_i = S_i theta with one theta for every axis, the
    arm's parameters (m3 a_s, m3 g, i_k a_s, f_v v_s, f_c): fitted on all axes at once,
    exact (rounding), and the fitted theta is the plant's."""
    rng = np.random.default_rng(6)
    b = make_basis(RBFParams(basis=basis, velocity_scale=3.0, acceleration_scale=10.0,
                             friction_width=EPS_C), 3, KIN)
    x, dx, alpha, dalpha, q, dq, J = _states(rng, 1500)
    m3, D, Cp, Jd = _tip_factorisation(q, dq)
    Ji = np.linalg.inv(J)
    JiT = np.swapaxes(Ji, -1, -2)
    M = DYN.inertia(q)
    F = ((JiT @ M @ Ji @ dalpha[..., None])[..., 0]
         + (JiT @ (Cp - M @ Ji @ Jd) @ Ji @ alpha[..., None])[..., 0]
         + (JiT @ (DYN.gravity(q) + DYN.friction(dq))[..., None])[..., 0])
    S = b(np.concatenate([x, dx, alpha, dalpha], -1), dq, q, J)
    assert S.shape == (1500, 3, b.size)
    if basis == 'regressor_axes':           # a constant per axis: theta_1 = m3 g there
        S = S.copy()
        S[:, 1:, 1] = 0.0
    theta, rel = _fit(S.reshape(-1, b.size), F.reshape(-1))
    print(f'{basis}: one theta for all axes, relative residual {rel:.2e}')
    assert rel < 1e-8
    d = D[0]
    want = [m3 * 10.0, m3 * DYN.g, d[0, 0] * 10.0, d[1, 1] * 10.0, d[2, 2] * 10.0,
            *[DYN.fv * 3.0] * 3, *[DYN.fc] * 3]
    np.testing.assert_allclose(theta, want, rtol=1e-7, atol=1e-7)


def test_shared_parameters_one_robot_equals_batched_and_rows_stay_equal():
    p = controller_params_from({'nn.basis': 'regressor_shared', 'nn.velocity_scale': 3.0,
                                'gamma': [1000.0] * 3, 'sigma': [1e-5] * 3})
    many = one_equals_batched(p, seed=9, norms=False)
    W = many.state.W
    np.testing.assert_array_equal(W[:, 0], W[:, 1])      # one theta: the rows are equal
    np.testing.assert_array_equal(W[:, 0], W[:, 2])
    st = many.state                             # (R3): -Gamma (sum_i S_i omega_i + sigma W)
    want = -1000.0 * (np.einsum('ni,nil->nl', st.omega, st.S)[:, None, :] + 1e-5 * st.W)
    np.testing.assert_allclose(st.pending_dW(), np.where(st.active[:, None, None], want, 0.0),
                               rtol=1e-12, atol=1e-12)
    # one theta needs one Gamma and one sigma: refused by the parameters themselves, so no
    # path (numpy, the C engine, the node's live sets) ever gets three
    with pytest.raises(ParameterError, match=r'the same on all three, got gamma '
                                             r'\[1000.0, 500.0, 1000.0\]'):
        controller_params_from({'nn.basis': 'regressor_shared', 'nn.velocity_scale': 3.0,
                                'gamma': [1000.0, 500.0, 1000.0], 'sigma': [1e-5] * 3})
    with pytest.raises(ParameterError, match=r'sigma \[1e-05, 1e-05, 0.001\]'):
        type(p)(**{**p.__dict__, 'sigma': np.array([1e-5, 1e-5, 1e-3])})
    controller_params_from({'nn.basis': 'regressor_axes', 'gamma': [1000.0, 500.0, 1000.0],
                            'sigma': [1e-5] * 3})          # a theta per axis: fine


@pytest.mark.parametrize('basis', ['regressor_axes', 'regressor_shared'])
def test_one_robot_path_equals_the_batched_formula(basis):
    """The scalar path of one robot (J^-1 by its adjugate) and the vectorised one agree."""
    rng = np.random.default_rng(10)
    b = make_basis(RBFParams(basis=basis, velocity_scale=3.0, acceleration_scale=3.0,
                             factor_limit=10.0), 3, KIN)
    x, dx, alpha, dalpha, q, dq, J = _states(rng, 50)
    Z = np.concatenate([x, dx, alpha * 3.0, dalpha * 3.0], -1)   # some entries clip at 10
    many = b(Z, dq, q, J)
    assert np.abs(many).max() == 10.0
    for i in range(50):
        np.testing.assert_allclose(b(Z[i], dq[i], q[i], J[i]), many[i], rtol=1e-12,
                                   atol=1e-12)
        np.testing.assert_allclose(b(Z[i:i + 1], dq[i:i + 1], q[i:i + 1], J[i:i + 1]),
                                   many[i:i + 1], rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize('basis', ['regressor', 'regressor_shared'])
def test_singular_jacobian_gives_no_force_not_an_error(basis):
    """On the singular cylinder (q3 = 0 or sin q2 = 0) J^-1 does not exist: S is 0 there, on
    the scalar and the batched path, and finite next to it."""
    b = make_basis(RBFParams(basis=basis, velocity_scale=3.0, factor_limit=10.0), 3, KIN)
    Z = np.full(12, 0.3)
    dq = np.array([0.1, -0.2, 0.05])
    for q in ([0.2, 0.0, 0.8], [0.2, 0.7, 0.0]):
        J = KIN.jacobian(np.array(q))
        assert np.all(b(Z, dq, q, J) == 0.0)
        ok = np.array([0.2, 0.7, 0.8])
        two = b(np.tile(Z, (2, 1)), np.tile(dq, (2, 1)), np.array([q, ok]),
                np.stack([J, KIN.jacobian(ok)]))
        assert np.all(two[0] == 0.0) and np.isfinite(two[1]).all() and np.any(two[1] != 0.0)
