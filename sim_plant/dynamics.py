"""Dynamics of the RRP arm (docs/derivations.md): M(q) qdd + C(q, qd) qd + G(q) + F(qd) = tau.

Constant model parameters (``RRPDynamicsParams``) are kept apart from the state. Every
function takes arrays with optional leading batch dimensions: q has shape (..., 3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ibnlf_ros.core.errors import ParameterError
from ibnlf_ros.core.kinematics import RRPKinematics
from ibnlf_ros.core.validate import axis_vector

__all__ = ['RRPDynamicsParams', 'RRPDynamics', 'PlantDivergedError']


class PlantDivergedError(RuntimeError):
    """The simulated state became non-finite or left any plausible range."""


@dataclass(frozen=True)
class RRPDynamicsParams:
    masses: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.85, 1.0]))   # m1..m3 [kg]
    l1: float = 0.3                      # [m]
    l2: float = 0.4                      # [m]
    gravity: float = 9.8                 # [m/s^2], along -x1
    friction_viscous: float = 2.0        # f_v [N m s / rad]
    friction_coulomb: float = 1.5        # f_c [N m]
    friction_epsilon: float = 0.01       # eps_c of tanh smoothing [rad/s]
    payload: float = 0.0                 # added to m3 [kg]
    mass_scale: float = 1.0              # multiplies m1, m2, m3
    friction_scale: float = 1.0          # multiplies f_v and f_c

    def __post_init__(self) -> None:
        object.__setattr__(self, 'masses', _positive('masses', self.masses))
        for name in ('l1', 'l2', 'friction_epsilon', 'mass_scale'):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0.0):
                raise ParameterError(f'{name} must be finite and > 0, got {v!r}')
        for name in ('gravity', 'friction_viscous', 'friction_coulomb', 'payload',
                     'friction_scale'):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0.0):
                raise ParameterError(f'{name} must be finite and >= 0, got {v!r}')

    @property
    def effective_masses(self) -> np.ndarray:
        m = self.masses * self.mass_scale
        return np.array([m[0], m[1], m[2] + self.payload])


def _positive(name, value):
    arr = axis_vector(name, value)
    if np.any(arr <= 0.0):
        raise ParameterError(f'{name} must be > 0, got {arr.tolist()}')
    return arr


class RRPDynamics:
    """M, C, G, F and the forward dynamics. ``m3`` may be a batch array (payload per run)."""

    def __init__(self, params: RRPDynamicsParams | None = None,
                 payload: np.ndarray | float | None = None) -> None:
        self.params = params or RRPDynamicsParams()
        p = self.params
        m1, m2, m3 = p.effective_masses
        self.m1, self.m2 = m1, m2
        # per-run payloads (Monte Carlo) add to m3 along the batch axis
        self.m3 = m3 if payload is None else m3 + np.asarray(payload, dtype=float)
        self.l1 = p.l1
        self.I1 = m1 * p.l1 ** 2 / 4.0
        self.I2 = m2 * p.l2 ** 2 / 4.0
        self.g = p.gravity
        self.fv = p.friction_viscous * p.friction_scale
        self.fc = p.friction_coulomb * p.friction_scale
        self.eps = p.friction_epsilon
        self.kinematics = RRPKinematics(p.l1)

    def _m3(self, like: np.ndarray) -> np.ndarray:
        return np.broadcast_to(self.m3, like.shape)

    def inertia(self, q: np.ndarray) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        q2, q3 = q[..., 1], q[..., 2]
        s, c = np.sin(q2), np.cos(q2)
        m3 = self._m3(q3)
        l1 = self.l1
        M = np.zeros(q.shape + (3,))
        M[..., 0, 0] = m3 * q3 ** 2 * s ** 2 + (self.m2 + m3) * l1 ** 2 + self.I1
        M[..., 0, 1] = M[..., 1, 0] = m3 * q3 * l1 * c
        M[..., 0, 2] = M[..., 2, 0] = m3 * l1 * s
        M[..., 1, 1] = m3 * q3 ** 2 + self.I2
        M[..., 2, 2] = m3
        return M

    def coriolis(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """C(q, qd) from the Christoffel symbols of M (so Mdot - 2C is skew)."""
        q = np.asarray(q, dtype=float)
        dq = np.asarray(dq, dtype=float)
        q2, q3 = q[..., 1], q[..., 2]
        d1, d2, d3 = dq[..., 0], dq[..., 1], dq[..., 2]
        s, c = np.sin(q2), np.cos(q2)
        m3 = self._m3(q3)
        l1 = self.l1
        C = np.zeros(q.shape + (3,))
        C[..., 0, 0] = m3 * (q3 ** 2 * s * c * d2 + q3 * s ** 2 * d3)
        C[..., 0, 1] = m3 * (q3 ** 2 * s * c * d1 - l1 * q3 * s * d2 + l1 * c * d3)
        C[..., 0, 2] = m3 * (q3 * s ** 2 * d1 + l1 * c * d2)
        C[..., 1, 0] = -m3 * q3 ** 2 * s * c * d1
        C[..., 1, 1] = m3 * q3 * d3
        C[..., 1, 2] = m3 * q3 * d2
        C[..., 2, 0] = -m3 * q3 * s ** 2 * d1
        C[..., 2, 1] = -m3 * q3 * d2
        return C

    def gravity(self, q: np.ndarray) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        q2, q3 = q[..., 1], q[..., 2]
        m3 = self._m3(q3)
        return np.stack([np.zeros_like(q3), -m3 * self.g * q3 * np.sin(q2),
                         m3 * self.g * np.cos(q2)], -1)

    def friction(self, dq: np.ndarray) -> np.ndarray:
        """F = f_v qd + f_c tanh(qd / eps_c), smoothed Coulomb."""
        dq = np.asarray(dq, dtype=float)
        return self.fv * dq + self.fc * np.tanh(dq / self.eps)

    def potential_energy(self, q: np.ndarray) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        return self._m3(q[..., 2]) * self.g * q[..., 2] * np.cos(q[..., 1])

    def energy(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        M = self.inertia(q)
        return 0.5 * np.einsum('...i,...ij,...j->...', dq, M, dq) + self.potential_energy(q)

    def acceleration(self, q: np.ndarray, dq: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """qdd from M qdd = tau - C qd - G - F, by a linear solve (never an inverse).

        The arithmetic is written once with plain operators so that it runs on Python floats
        (one arm: about 10x faster than numpy on 3-vectors) and on numpy arrays (a batch).
        The solve is an LDL^T factorisation of the symmetric positive definite M (M23 = 0).
        """
        q = np.asarray(q, dtype=float)
        if q.size == 3 and np.size(self.m3) == 1:
            out = self._accel(*q.ravel().tolist(), *np.asarray(dq, dtype=float).ravel().tolist(),
                              *np.asarray(tau, dtype=float).ravel().tolist(),
                              float(np.ravel(self.m3)[0]), math.sin, math.cos, math.tanh)
            return np.array(out).reshape(q.shape)
        dq = np.asarray(dq, dtype=float)
        tau = np.asarray(tau, dtype=float)
        return np.stack(self._accel(q[..., 0], q[..., 1], q[..., 2], dq[..., 0], dq[..., 1],
                                    dq[..., 2], tau[..., 0], tau[..., 1], tau[..., 2],
                                    self._m3(q[..., 2]), np.sin, np.cos, np.tanh), -1)

    def _accel(self, q1, q2, q3, d1, d2, d3, t1, t2, t3, m3, sin, cos, tanh):
        s, c = sin(q2), cos(q2)
        l1 = self.l1
        # M (docs/derivations.md)
        m11 = m3 * q3 * q3 * s * s + (self.m2 + m3) * l1 * l1 + self.I1
        m12 = m3 * q3 * l1 * c
        m13 = m3 * l1 * s
        m22 = m3 * q3 * q3 + self.I2
        m33 = m3
        # C qd from the Christoffel symbols (the rows of C times qd)
        h1 = m3 * ((q3 * q3 * s * c * d2 + q3 * s * s * d3) * d1
                   + (q3 * q3 * s * c * d1 - l1 * q3 * s * d2 + l1 * c * d3) * d2
                   + (q3 * s * s * d1 + l1 * c * d2) * d3)
        h2 = m3 * (-q3 * q3 * s * c * d1 * d1 + q3 * d3 * d2 + q3 * d2 * d3)
        h3 = m3 * (-q3 * s * s * d1 * d1 - q3 * d2 * d2)
        # right-hand side: tau - C qd - G - F
        fv, fc, eps, g = self.fv, self.fc, self.eps, self.g
        r1 = t1 - h1 - (fv * d1 + fc * tanh(d1 / eps))
        r2 = t2 - h2 + m3 * g * q3 * s - (fv * d2 + fc * tanh(d2 / eps))
        r3 = t3 - h3 - m3 * g * c - (fv * d3 + fc * tanh(d3 / eps))
        # LDL^T of M with M23 = 0, then forward/back substitution
        D1 = m11
        L21 = m12 / D1
        L31 = m13 / D1
        D2 = m22 - L21 * L21 * D1
        L32 = -L21 * L31 * D1 / D2
        D3 = m33 - L31 * L31 * D1 - L32 * L32 * D2
        y1 = r1
        y2 = r2 - L21 * y1
        y3 = r3 - L31 * y1 - L32 * y2
        a3 = y3 / D3
        a2 = y2 / D2 - L32 * a3
        a1 = y1 / D1 - L21 * a2 - L31 * a3
        return a1, a2, a3
