"""Fixed-step RK4 with substeps under a zero-order-hold torque."""

from __future__ import annotations

import numpy as np

from .dynamics import PlantDivergedError, RRPDynamics

__all__ = ['rk4_hold', 'check_state']

# Beyond these the RRP state is physically meaningless (joints spinning at >1e4 rad/s, or a
# prismatic joint 1 km long); stop instead of integrating nonsense.
_Q_LIMIT = 1e3
_DQ_LIMIT = 1e4


def rk4_hold(dyn: RRPDynamics, q: np.ndarray, dq: np.ndarray, tau: np.ndarray, dt: float,
             substeps: int) -> tuple[np.ndarray, np.ndarray]:
    """Integrate from t to t + dt with tau held, using ``substeps`` classic RK4 steps."""
    h = dt / substeps
    for _ in range(substeps):
        k1q, k1v = dq, dyn.acceleration(q, dq, tau)
        q2, v2 = q + 0.5 * h * k1q, dq + 0.5 * h * k1v
        k2q, k2v = v2, dyn.acceleration(q2, v2, tau)
        q3, v3 = q + 0.5 * h * k2q, dq + 0.5 * h * k2v
        k3q, k3v = v3, dyn.acceleration(q3, v3, tau)
        q4, v4 = q + h * k3q, dq + h * k3v
        k4q, k4v = v4, dyn.acceleration(q4, v4, tau)
        q = q + (h / 6.0) * (k1q + 2.0 * k2q + 2.0 * k3q + k4q)
        dq = dq + (h / 6.0) * (k1v + 2.0 * k2v + 2.0 * k3v + k4v)
    return q, dq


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
