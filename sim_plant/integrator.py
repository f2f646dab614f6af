"""Fixed-step RK4 with substeps under a zero-order-hold torque."""

from __future__ import annotations

import math

import numpy as np

from .dynamics import PlantDivergedError, RRPDynamics

__all__ = ['rk4_hold', 'check_state']

# Beyond these the RRP state is physically meaningless (joints spinning at >1e4 rad/s, or a
# prismatic joint 1 km long); stop instead of integrating nonsense.
_Q_LIMIT = 1e3
_DQ_LIMIT = 1e4


def rk4_hold(dyn, q: np.ndarray, dq: np.ndarray, tau: np.ndarray, dt: float,
             substeps: int) -> tuple[np.ndarray, np.ndarray]:
    """Integrate from t to t + dt with tau held, using ``substeps`` classic RK4 steps."""
    if isinstance(dyn, RRPDynamics) and np.size(q) == 3 and np.size(dyn.m3) == 1:
        return _rk4_one_arm(dyn, q, dq, tau, dt, substeps)
    if hasattr(dyn, 'row_acceleration') and np.ndim(q) == 2 and np.shape(q)[0] == 1:
        # one arm of a URDF batch: the same steps on its row (element by element the same
        # arithmetic), without the batch bookkeeping in each of the 4 * substeps calls
        q, dq = np.asarray(q, dtype=float), np.asarray(dq, dtype=float)
        tau = np.broadcast_to(np.asarray(tau, dtype=float), q.shape)[0]
        q1, dq1 = _rk4(dyn.row_acceleration(0), q[0], dq[0], tau, dt / substeps, substeps)
        return q1[None], dq1[None]
    return _rk4(dyn.acceleration, q, dq, tau, dt / substeps, substeps)


def _rk4(acceleration, q, dq, tau, h, substeps):
    for _ in range(substeps):
        k1q, k1v = dq, acceleration(q, dq, tau)
        q2, v2 = q + 0.5 * h * k1q, dq + 0.5 * h * k1v
        k2q, k2v = v2, acceleration(q2, v2, tau)
        q3, v3 = q + 0.5 * h * k2q, dq + 0.5 * h * k2v
        k3q, k3v = v3, acceleration(q3, v3, tau)
        q4, v4 = q + h * k3q, dq + h * k3v
        k4q, k4v = v4, acceleration(q4, v4, tau)
        q = q + (h / 6.0) * (k1q + 2.0 * k2q + 2.0 * k3q + k4q)
        dq = dq + (h / 6.0) * (k1v + 2.0 * k2v + 2.0 * k3v + k4v)
    return q, dq


def _rk4_one_arm(dyn, q, dq, tau, dt, substeps):
    """The same RK4 on Python floats for one arm (no per-operation numpy overhead)."""
    shape = np.shape(q)
    x = np.asarray(q, dtype=float).ravel().tolist() + np.asarray(dq, dtype=float).ravel().tolist()
    t1, t2, t3 = np.asarray(tau, dtype=float).ravel().tolist()
    m3 = float(np.ravel(dyn.m3)[0])
    sin, cos, tanh = math.sin, math.cos, math.tanh
    acc = dyn._accel
    h = dt / substeps

    def f(s):
        a = acc(s[0], s[1], s[2], s[3], s[4], s[5], t1, t2, t3, m3, sin, cos, tanh)
        return (s[3], s[4], s[5], a[0], a[1], a[2])

    for _ in range(substeps):
        k1 = f(x)
        k2 = f([xi + 0.5 * h * ki for xi, ki in zip(x, k1)])
        k3 = f([xi + 0.5 * h * ki for xi, ki in zip(x, k2)])
        k4 = f([xi + h * ki for xi, ki in zip(x, k3)])
        x = [xi + (h / 6.0) * (a + 2.0 * b + 2.0 * c + d)
             for xi, a, b, c, d in zip(x, k1, k2, k3, k4)]
    return np.array(x[:3]).reshape(shape), np.array(x[3:]).reshape(shape)


def check_state(t: float, q: np.ndarray, dq: np.ndarray) -> None:
    """Raise PlantDivergedError naming the time and state when the state has diverged."""
    bad = (~np.all(np.isfinite(q), axis=-1)) | (~np.all(np.isfinite(dq), axis=-1)) \
        | np.any(np.abs(q) > _Q_LIMIT, axis=-1) | np.any(np.abs(dq) > _DQ_LIMIT, axis=-1)
    if np.any(bad):
        i = int(np.flatnonzero(np.atleast_1d(bad))[0])
        qs, dqs = np.atleast_2d(q)[i], np.atleast_2d(dq)[i]
        raise PlantDivergedError(
            f'plant state diverged at t = {t:.6f} s (run {i}): q = {qs.tolist()}, '
            f'dq = {dqs.tolist()}; expected finite |q| <= {_Q_LIMIT:g} and |dq| <= '
            f'{_DQ_LIMIT:g}')
