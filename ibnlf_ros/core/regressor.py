"""A rigid-body regressor basis for the RRP arm: weights that are properties of the arm (issue 18).

The NN of the paper stands in for F*(Z) = M_x alpha_dot + C_x alpha + G_x + F_x ((D2) of
docs/derivations.md). The lattice basis (``ibnlf_ros.core.structured``) learns it node by node,
so what a run learns is a fit along the path it visited. Rigid-body dynamics are linear in a
few constant parameters: with the reference joint velocity and acceleration

    dq_r = J^-1 alpha,    ddq_r = J^-1 (alpha_dot - J_dot dq_r),    (J_dot from q and dq)

the task-space force is F* = J^-T (M ddq_r + C dq_r + G + F(dq)) = J^-T Y(q, dq, dq_r, ddq_r) theta
with a constant theta. For the RRP chain (docs/derivations.md, "The RRP plant"), whose prismatic
link carries its mass at the tip (M = m3 J^T J + diag(i1, i2, i3), gravity along -x1), that is
((R1)-(R3) of docs/derivations.md)

    F* = m3 (alpha_dot + g e1) + J^-T [i_k ddq_r,k]_k + J^-T [f_v,k dq_k]_k
         + J^-T [f_c,k tanh(dq_k / eps_c)]_k:

a point mass at the tip has M_x = m3 I and, with the factorisation C = m3 J^T J_dot, C_x = 0;
the joint-space inertias i_k, viscous and Coulomb friction per joint enter through J^-T. So

    S = [alpha_dot / a_s (3), 1 (1), vec(J^-T diag(ddq_r)) / a_s (9), vec(J^-T diag(dq)) / v_s (9),
         vec(J^-T diag(tanh(dq / eps_f))) (9)]   (l = 31)

serves every axis (``nn.basis: regressor``), each axis i with its own weights: the ideal W*_i
picks the entries of row i (m3 a_s on alpha_dot_i, m3 g on 1 for i = 1, i_k a_s on
(J^-T)_ik ddq_r,k, f_v,k v_s, f_c,k) and is a constant, the same on every path. Two per-axis
options give axis i only row i, S_i (11,), so S is (..., 3, 11) and the law uses W_i^T S_i:
``regressor_axes`` (a constant force on every axis; each axis adapts its own copy of theta)
and ``regressor_shared`` (the constant force along x1 only, gravity; one theta for all axes,
W's rows equal, adapted by theta_dot = -Gamma (sum_i S_i omega_i + sigma theta): (R3) of
docs/derivations.md). The controller knows J (the kinematics), not theta.
``factor_limit`` > 0 clips every entry to +-limit (0: no clip), so S is bounded for any state.
One robot of a per-axis option takes a scalar path (``_one``, J^-1 by its adjugate).

Only the RRP arm (``RRPKinematics``): J_dot is its analytic derivative, and the structure
(a point mass at the tip, constant joint inertias) is that arm's; another model is refused.
Measured for issue 18's warm start: docs/scenarios.md ("A basis whose weights are the arm's").
"""

from __future__ import annotations

import math

import numpy as np

from .errors import ParameterError

__all__ = ['RegressorBasis', 'REGRESSOR_FACTORS', 'AXIS_FACTORS', 'SHARED_FACTORS',
           'rrp_jacobian_dot']

REGRESSOR_FACTORS = (
    *(f'dalpha{j}' for j in (1, 2, 3)), '1',
    *(f'Jit{j}{k}*ddqr{k}' for j in (1, 2, 3) for k in (1, 2, 3)),
    *(f'Jit{j}{k}*dq{k}' for j in (1, 2, 3) for k in (1, 2, 3)),
    *(f'Jit{j}{k}*tanh(dq{k})' for j in (1, 2, 3) for k in (1, 2, 3)))

# per axis i (nn.basis regressor_axes): row i of the above, S_i (11,)
AXIS_FACTORS = ('dalpha_i', '1', *(f'Jit_i{k}*ddqr{k}' for k in (1, 2, 3)),
                *(f'Jit_i{k}*dq{k}' for k in (1, 2, 3)),
                *(f'Jit_i{k}*tanh(dq{k})' for k in (1, 2, 3)))

# one theta for every axis (nn.basis regressor_shared): S_i with a constant force along x1
# (gravity, task axis x1 vertical) only
SHARED_FACTORS = ('dalpha_i', 'e_i1', *AXIS_FACTORS[2:])


SINGULAR = 1e-12          # |det J| below this: S = 0 (the RRP arm's det J = -q3^2 sin q2)


def rrp_jacobian_dot(q: np.ndarray, dq: np.ndarray, l1: float) -> np.ndarray:
    """J_dot = sum_k dJ/dq_k dq_k of ``RRPKinematics.jacobian``: (..., 3, 3)."""
    q1, q2, q3 = q[..., 0], q[..., 1], q[..., 2]
    d1, d2, d3 = dq[..., 0], dq[..., 1], dq[..., 2]
    s, c = np.sin(q2), np.cos(q2)
    s1, c1 = np.sin(q1), np.cos(q1)
    Jd = np.empty(q.shape[:-1] + (3, 3))
    Jd[..., 0, 0] = 0.0
    Jd[..., 0, 1] = -d3 * s - q3 * c * d2
    Jd[..., 0, 2] = -s * d2
    Jd[..., 1, 0] = -l1 * c1 * d1 - d3 * s * c1 - q3 * c * c1 * d2 + q3 * s * s1 * d1
    Jd[..., 1, 1] = -d3 * c * s1 + q3 * s * s1 * d2 - q3 * c * c1 * d1
    Jd[..., 1, 2] = -c * s1 * d2 - s * c1 * d1
    Jd[..., 2, 0] = -l1 * s1 * d1 - d3 * s * s1 - q3 * c * s1 * d2 - q3 * s * c1 * d1
    Jd[..., 2, 1] = d3 * c * c1 - q3 * s * c1 * d2 - q3 * c * s1 * d1
    Jd[..., 2, 2] = c * c1 * d2 - s * s1 * d1
    return Jd


def _jacobian_dot_one(q: list, dq: list, l1: float) -> list:
    """``rrp_jacobian_dot`` of one robot on floats (the same expressions): rows of J_dot."""
    q1, q2, q3 = q
    d1, d2, d3 = dq
    s, c = math.sin(q2), math.cos(q2)
    s1, c1 = math.sin(q1), math.cos(q1)
    return [[0.0, -d3 * s - q3 * c * d2, -s * d2],
            [-l1 * c1 * d1 - d3 * s * c1 - q3 * c * c1 * d2 + q3 * s * s1 * d1,
             -d3 * c * s1 + q3 * s * s1 * d2 - q3 * c * c1 * d1, -c * s1 * d2 - s * c1 * d1],
            [-l1 * s1 * d1 - d3 * s * s1 - q3 * c * s1 * d2 - q3 * s * c1 * d1,
             d3 * c * c1 - q3 * s * c1 * d2 - q3 * c * s1 * d1, c * c1 * d2 - s * s1 * d1]]


class RegressorBasis:
    """S(Z, dq, q, J) for Z (..., 12) = [x, dx, alpha, dalpha]: (..., 31) for ``regressor``,
    (..., 3, 11) per axis (module docstring). Where J is singular (|det J| < ``SINGULAR``, on
    the cylinder the RRP guards keep the arm off) S is 0: no NN force and no learning there."""

    needs_dq = True
    needs_q = True

    def __init__(self, params, n_joints: int = 3, kinematics=None,
                 per_axis: bool = False, shared: bool = False) -> None:
        if int(n_joints) != 3 or (kinematics is not None
                                  and getattr(kinematics, 'guards', None) != 'rrp'):
            raise ParameterError(f'nn.basis {params.basis} is derived for the RRP arm (3 '
                                 f'joints), got a model with {n_joints} joints '
                                 f'({type(kinematics).__name__})')
        self.params = params
        self.n_joints = 3
        self.l1 = float(getattr(kinematics, 'l1', 0.3))
        self.shared = bool(shared)
        self.per_axis = bool(per_axis) or self.shared
        self.factors = len(SHARED_FACTORS if self.shared else
                           AXIS_FACTORS if self.per_axis else REGRESSOR_FACTORS)
        self.size = self.factors
        self._inv_a = 1.0 / params.acceleration_scale
        self._inv_v = 1.0 / params.velocity_scale
        self._inv_f = 1.0 / params.friction_width
        self._limit = params.factor_limit

    @property
    def nodes(self) -> int:
        return self.size

    def parts(self, Z, dq, q, J):
        """(J^-T (..., 3, 3), dq_r, ddq_r (..., 3)) of the module docstring."""
        alpha, dalpha = Z[..., 6:9], Z[..., 9:12]
        J = np.where(self._singular(J)[..., None, None], np.eye(3), J)   # S is 0 there
        dq_r = np.linalg.solve(J, alpha[..., None])[..., 0]
        Jd = rrp_jacobian_dot(q, dq, self.l1)
        ddq_r = np.linalg.solve(J, (dalpha - (Jd @ dq_r[..., None])[..., 0])[..., None])[..., 0]
        Jit = np.linalg.inv(np.swapaxes(J, -1, -2))
        return Jit, dq_r, ddq_r

    def __call__(self, Z, dq=None, q=None, J=None) -> np.ndarray:
        if dq is None or q is None or J is None:
            raise ValueError('the regressor basis needs dq, q and J (the joint state and the '
                             'Jacobian)')
        Z = np.asarray(Z, dtype=float)
        if self.per_axis and Z.shape in ((12,), (1, 12)) and np.size(dq) == 3:
            S = self._one(Z.ravel().tolist(), np.ravel(dq).tolist(), np.ravel(q).tolist(),
                          np.reshape(J, 9).tolist())
            return S if Z.ndim == 1 else S[None]
        dq = np.broadcast_to(np.asarray(dq, dtype=float), Z.shape[:-1] + (3,))
        q = np.broadcast_to(np.asarray(q, dtype=float), Z.shape[:-1] + (3,))
        J = np.broadcast_to(np.asarray(J, dtype=float), Z.shape[:-1] + (3, 3))
        Jit, _, ddq_r = self.parts(Z, dq, q, J)
        lead = Z.shape[:-1]
        singular = self._singular(J)
        if self.per_axis:              # S_i = row i: (..., 3, 11)
            one = (np.broadcast_to(np.array([[1.0], [0.0], [0.0]]), lead + (3, 1))
                   if self.shared else np.ones(lead + (3, 1)))
            S = np.concatenate([
                Z[..., 9:12, None] * self._inv_a, one,
                Jit * ddq_r[..., None, :] * self._inv_a, Jit * dq[..., None, :] * self._inv_v,
                Jit * np.tanh(dq * self._inv_f)[..., None, :]], axis=-1)
            if self._limit > 0.0:
                np.clip(S, -self._limit, self._limit, out=S)
            return np.where(singular[..., None, None], 0.0, S)
        S = np.concatenate([
            Z[..., 9:12] * self._inv_a, np.ones(lead + (1,)),
            (Jit * ddq_r[..., None, :]).reshape(lead + (9,)) * self._inv_a,
            (Jit * dq[..., None, :]).reshape(lead + (9,)) * self._inv_v,
            (Jit * np.tanh(dq * self._inv_f)[..., None, :]).reshape(lead + (9,))], axis=-1)
        if self._limit > 0.0:
            np.clip(S, -self._limit, self._limit, out=S)
        return np.where(singular[..., None], 0.0, S)

    @staticmethod
    def _singular(J) -> np.ndarray:
        return ~(np.abs(np.linalg.det(J)) >= SINGULAR)

    def _one(self, z: list, dq: list, q: list, j: list) -> np.ndarray:
        """S (3, m) of one robot (per-axis options): ``__call__``'s expressions on floats, J^-1
        by its adjugate (J is 3 x 3 and, off the singular cylinder, well conditioned)."""
        a, b, c, d, e, f, g, h, k = j
        A, B, C = e * k - f * h, f * g - d * k, d * h - e * g       # cofactors of row 1
        det = a * A + b * B + c * C
        if not abs(det) >= SINGULAR:
            return np.zeros((3, self.factors))
        r = 1.0 / det
        # J^-1 = adj(J) / det; rows of J^-1
        inv = [[A * r, (c * h - b * k) * r, (b * f - c * e) * r],
               [B * r, (a * k - c * g) * r, (c * d - a * f) * r],
               [C * r, (b * g - a * h) * r, (a * e - b * d) * r]]
        al, da = z[6:9], z[9:12]
        dqr = [inv[m][0] * al[0] + inv[m][1] * al[1] + inv[m][2] * al[2] for m in range(3)]
        Jd = _jacobian_dot_one(q, dq, self.l1)
        rhs = [da[m] - (Jd[m][0] * dqr[0] + Jd[m][1] * dqr[1] + Jd[m][2] * dqr[2])
               for m in range(3)]
        ddqr = [inv[m][0] * rhs[0] + inv[m][1] * rhs[1] + inv[m][2] * rhs[2] for m in range(3)]
        ia, iv, ifr = self._inv_a, self._inv_v, self._inv_f
        th = [math.tanh(w * ifr) for w in dq]
        rows = []
        for i in range(3):
            jit = (inv[0][i], inv[1][i], inv[2][i])                 # row i of J^-T
            one = ([1.0 if i == 0 else 0.0] if self.shared else [1.0])
            rows.append([da[i] * ia, *one, *(jit[m] * ddqr[m] * ia for m in range(3)),
                         *(jit[m] * dq[m] * iv for m in range(3)),
                         *(jit[m] * th[m] for m in range(3))])
        S = np.array(rows)
        if self._limit > 0.0:
            np.clip(S, -self._limit, self._limit, out=S)
        return S
