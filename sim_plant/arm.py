"""The simulated arm as the plant node and the offline simulator both step it.

``SimulatedArm`` owns the true state, the measurement noise stream and the uncertainty knobs
(payload step, disturbance), so that a lockstep ROS run and an offline run integrate the very
same way. Batched: N arms at once (Monte Carlo), each with its own payload.

``freeze_diverged`` (batches, off by default): a run whose state diverges (non-finite, or
beyond the plausible range of ``integrator.check_state``) is held at its last plausible
state from then on and flagged in ``diverged`` (the time in ``diverged_at``), so that one
unstable run does not end the N - 1 others; off, the divergence raises as for one arm.
"""

from __future__ import annotations

import numpy as np

from .config import PlantConfig
from .integrator import _DQ_LIMIT, _Q_LIMIT, check_state, rk4_hold

__all__ = ['SimulatedArm']


class SimulatedArm:
    def __init__(self, config: PlantConfig, q0=None, dq0=None, payloads=None,
                 freeze_diverged: bool = False) -> None:
        self.config = config
        if q0 is None:
            q0, dq0 = config.initial_state()
        self.q = np.array(q0, dtype=float)
        self.dq = np.zeros_like(self.q) if dq0 is None else np.array(dq0, dtype=float)
        self._payloads = None if payloads is None else np.asarray(payloads, dtype=float)
        self._stepped = False
        self.dyn = config.make_dynamics(0.0, self._payloads)
        self.rng = np.random.default_rng(config.noise_seed)
        self.step_index = 0          # the state is at t = step_index * dt
        self.applied = np.zeros_like(self.q)
        self.freeze_diverged = bool(freeze_diverged)
        self.diverged = np.zeros(self.q.shape[:-1], dtype=bool)
        self.diverged_at = np.full(self.q.shape[:-1], np.nan)

    @property
    def t(self) -> float:
        return self.step_index * self.config.dt

    @property
    def stamp_ns(self) -> int:
        """Exact sim time in integer nanoseconds (what the header stamp carries)."""
        return int(round(self.step_index * self.config.dt * 1e9))

    def measure(self) -> tuple[np.ndarray, np.ndarray]:
        """Measured (q, qd), with the configured Gaussian noise."""
        sq, sv = self.config.noise
        q, dq = self.q, self.dq
        if sq > 0.0:
            q = q + self.rng.normal(0.0, sq, q.shape)
        if sv > 0.0:
            dq = dq + self.rng.normal(0.0, sv, dq.shape)
        return q, dq

    def advance(self, tau_cmd: np.ndarray) -> None:
        """Integrate one sample with tau held; raises PlantDivergedError naming t and state."""
        c = self.config
        tau = np.clip(np.asarray(tau_cmd, dtype=float), -c.effort_limit, c.effort_limit)
        if self.t >= c.disturbance_start:
            tau = tau + c.disturbance
        self.applied = tau
        if 0.0 <= c.payload_step_time <= self.t and not self._stepped:
            self._stepped = True
            self.dyn = c.make_dynamics(c.payload_step_mass, self._payloads)
        if self.freeze_diverged:
            with np.errstate(all='ignore'):
                q, dq = rk4_hold(self.dyn, self.q, self.dq, tau, c.dt, c.substeps)
            bad = self.diverged | ~(np.all(np.isfinite(q), -1) & np.all(np.isfinite(dq), -1)
                                    & np.all(np.abs(q) <= _Q_LIMIT, -1)
                                    & np.all(np.abs(dq) <= _DQ_LIMIT, -1))
            self.step_index += 1
            new = bad & ~self.diverged
            self.diverged_at = np.where(new, self.t, self.diverged_at)
            self.diverged = bad
            self.q = np.where(bad[..., None], self.q, q)
            self.dq = np.where(bad[..., None], self.dq, dq)
            return
        self.q, self.dq = rk4_hold(self.dyn, self.q, self.dq, tau, c.dt, c.substeps)
        self.step_index += 1
        check_state(self.t, self.q, self.dq)
