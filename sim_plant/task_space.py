"""The RRP arm's dynamics seen in task space: what the controller's NN has to learn.

With x = p(q), dx = J dq and q_ddot = J^-1 (x_ddot - Jdot dq), the joint dynamics
M q_ddot + C dq + G + F = tau become, for tau = J^T tau_x (the paper's (2), friction added),

    M_x x_ddot + C_x dx + G_x + F_x = tau_x,
    M_x = J^-T M J^-1,  C_x = J^-T (C - M J^-1 Jdot) J^-1,  G_x = J^-T G,  F_x = J^-T F(dq).

C(q, dq) and Jdot are linear in dq = J^-1 dx, so C_x(x, dx) is linear in dx. The function the
adaptive law needs (docs/derivations.md, (D3)) is

    F*(x, dx, alpha, dalpha) = M_x dalpha + C_x alpha + G_x + F_x
                             = J^-T [M J^-1 (dalpha - Jdot J^-1 alpha) + C J^-1 alpha + G + F].

For the plant and the tests only: the controller never imports this module.
"""

from __future__ import annotations

import numpy as np

__all__ = ['jacobian_dot', 'task_space_function', 'task_space_matrices']


def jacobian_dot(kin, q: np.ndarray, dq: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """dJ/dt = d/ds J(q + s dq) at s = 0, a central difference (J is smooth), (..., 3, 3)."""
    return (kin.jacobian(q + h * dq) - kin.jacobian(q - h * dq)) / (2.0 * h)


def task_space_matrices(dyn, kin, q: np.ndarray, dq: np.ndarray):
    """(M_x, C_x, G_x, F_x) at (q, dq), batched over leading dimensions."""
    J = kin.jacobian(q)
    Jinv = np.linalg.inv(J)
    JinvT = np.swapaxes(Jinv, -1, -2)
    M = dyn.inertia(q)
    Mx = JinvT @ M @ Jinv
    Cx = JinvT @ (dyn.coriolis(q, dq) - M @ Jinv @ jacobian_dot(kin, q, dq)) @ Jinv
    Gx = (JinvT @ dyn.gravity(q)[..., None])[..., 0]
    Fx = (JinvT @ dyn.friction(dq)[..., None])[..., 0]
    return Mx, Cx, Gx, Fx


def task_space_function(dyn, kin, x: np.ndarray, dx: np.ndarray, alpha: np.ndarray,
                        dalpha: np.ndarray) -> np.ndarray:
    """F*(x, dx, alpha, dalpha) = M_x dalpha + C_x alpha + G_x + F_x, (..., 3); x by IK."""
    q = kin.ik(x)
    dq = np.linalg.solve(kin.jacobian(q), dx[..., None])[..., 0]
    Mx, Cx, Gx, Fx = task_space_matrices(dyn, kin, q, dq)
    return ((Mx @ dalpha[..., None])[..., 0] + (Cx @ alpha[..., None])[..., 0] + Gx + Fx)
