"""The laws the iBLF is compared with, behind the step interface of ``IblfController``.

Every law here has ``step(q, dq, x_ref, dx_ref, ddx_ref, dt) -> (tau, StepDiagnostics)``,
takes a batch of N robots (q, dq (N, n); references (N, 3) or (3,)) and never reads a clock.
They are written for any arm with ``n`` joints whose kinematics give ``fk(q) -> (..., 3)``
and ``jacobian(q) -> (..., 3, n)``; the RRP arm is n = 3. Gains come from the same
``ControllerParams`` as the iBLF (kz, kw, and the NN of the scenario), so a study compares
barriers, not tunings.

- ``nn`` (``AdaptiveNNLaw(barrier='quadratic')``): the adaptive RBF law of the paper,
  (19)-(23), with the quadratic Lyapunov function V1 = z^T z / 2 in place of the iBLF (6):
  alpha = dx_d - kz z and phi = z. It is the quadratic-Lyapunov design that Tee, Ge and Tay
  compare their BLF with (Automatica 45 (2009) 918-927, section 5); without a barrier nothing
  keeps x inside the box.
- ``blf`` (``AdaptiveNNLaw(barrier='log')``): the log-type barrier Lyapunov function of Tee,
  Ge and Tay (2009), in its asymmetric, time-varying form (Tee, Ren and Ge, "Control of
  nonlinear systems with time-varying output constraints", Automatica 47 (2011) 2511-2516):

      V1_i = (kc_i^2 / 2) log(b_i^2 / (b_i^2 - z_i^2)),
      b_i = kc_i - x_d,i for z_i >= 0 (the room to the upper wall), kc_i + x_d,i for z_i < 0,

  so that V1 is finite exactly while |x_i| < kc_i, the iBLF's constraint, and the law needs
  only |x(0)| < kc (the symmetric constant-bound form of 2009, b = kc - max |x_d|, would need
  |z_2(0)| < 0.3 m; the paper's start has z_2(0) = 1.64 m). The factor kc^2 makes
  V1 ~ z^2 / 2 near z = 0 and x_d = 0, as the quadratic and the iBLF, so the three laws differ
  only in the barrier. dV1/dt = phi (dz - z db/dt / b) with phi = kc^2 z / (b^2 - z^2), and
  alpha = dx_d - kz z + z (db/dt) / b gives dV1/dt = phi (omega - kz z) with omega = dx - alpha.
  The same NN, adaptation and robust term as the paper's then follow unchanged.
- ``pd`` (``TaskPD``): task-space PD with gravity compensation, tau = J^T (-Kp z - Kd dz) + G(q)
  (Takegaki and Arimoto, "A new feedback method for dynamic control of manipulators",
  J. Dyn. Sys., Meas., Control 103 (1981) 119-125), with Kp = kz kw and Kd = kw, the gains the
  quadratic backstepping law has without its NN.
- ``ctc`` (``ComputedTorque``): computed torque with the true model, the unconstrained upper
  bound (Khatib's operational-space form, IEEE J. Robot. Autom. 3 (1987) 43-53):
  ddq = J^+ (a - dJ dq), tau = M ddq + C dq + G + F, a = ddx_d - (kz + kw) dz - kz kw z, so the
  error obeys dd z + (kz + kw) dz + kz kw z = 0 (poles -kz and -kw) on the true model.

``pd`` and ``ctc`` are the only laws that see the dynamics (``dynamics``: ``inertia``,
``coriolis``, ``gravity``, ``friction`` as ``sim_plant.dynamics.RRPDynamics``); the rest are
model-free, as the iBLF. None of these has the iBLF's safety filter of ``saturation`` (brake,
keep-out wall, push-back): each is the law as published, clipped per joint at effort_limit.
Like the iBLF, the adaptive laws freeze adaptation while the command is clipped (anti-windup)
and while the box is violated.
"""

from __future__ import annotations

import numpy as np

from .controller import (
    AdaptiveState,
    ControllerParams,
    IblfController,
    StepDiagnostics,
    check_dt,
)
from .errors import NonFiniteInputError, ParameterError, ReferenceError_, ShapeError
from .kinematics import RRPKinematics
from .rbf import make_basis

__all__ = ['LAWS', 'MODEL_FREE_LAWS', 'MODEL_LAWS', 'make_law', 'AdaptiveNNLaw', 'TaskPD',
           'ComputedTorque', 'quadratic_terms', 'log_barrier_terms', 'log_barrier_value']

LAWS = ('iblf', 'blf', 'nn', 'pd', 'ctc')
MODEL_FREE_LAWS = ('iblf', 'blf', 'nn')
MODEL_LAWS = ('pd', 'ctc')

# a margin b - |z| below this share of kc counts as the wall: the log barrier is evaluated
# there instead (finite, huge, so the effort clips towards the inside)
_WALL = 1e-9


def quadratic_terms(x, dx, xd, dxd, ddxd, kc, kz):
    """(alpha, dalpha, phi) of V1 = z^2 / 2: alpha = dx_d - kz z, phi = z."""
    z = x - xd
    return dxd - kz * z, ddxd - kz * (dx - dxd), z


def _bound(x, xd, kc):
    """(s, b, db/dxd-sign): s = sign(z) (+1 at z = 0), b = kc - s x_d, and b - |z| = kc - s x."""
    s = np.where(x - xd >= 0.0, 1.0, -1.0)
    return s, kc - s * xd, kc - s * x


def log_barrier_value(x, xd, kc):
    """V1 = (kc^2 / 2) log(b^2 / (b^2 - z^2)) of ``blf``; +inf on or outside the wall."""
    x, xd, kc = (np.asarray(v, dtype=float) for v in (x, xd, kc))
    s, b, room = _bound(x, xd, kc)
    z = x - xd
    with np.errstate(divide='ignore', invalid='ignore'):
        # log(b^2 / (b^2 - z^2)): by log1p near z = 0, by the exact room b - |z| near the wall
        near = -np.log1p(-(z / b) ** 2)
        far = 2.0 * np.log(b) - np.log(room) - np.log(b + np.abs(z))
        v = 0.5 * kc * kc * np.where(np.abs(z) < 0.5 * b, near, far)
    return np.where(room > 0.0, v, np.inf)


def log_barrier_terms(x, dx, xd, dxd, ddxd, kc, kz):
    """(alpha, dalpha, phi) of the asymmetric time-varying log barrier (module docstring).

    With b = kc - s x_d (s = sign z, constant between crossings of z = 0):
    db/dt = -s dx_d, d2b/dt2 = -s ddx_d, and
    alpha = dx_d - kz z + z db / b,
    dalpha = ddx_d - kz dz + (dz db + z d2b) / b - z db^2 / b^2,
    phi = kc^2 z / ((b - |z|)(b + |z|)),  b - |z| = kc - s x  (no cancellation).
    """
    s, b, room = _bound(x, xd, kc)
    room = np.maximum(room, _WALL * kc)      # on or past the wall: the barrier at the wall
    z = x - xd
    dz = dx - dxd
    db, ddb = -s * dxd, -s * ddxd
    alpha = dxd - kz * z + z * db / b
    dalpha = ddxd - kz * dz + (dz * db + z * ddb) / b - z * db * db / (b * b)
    phi = kc * kc * z / (room * (b + np.abs(z)))
    return alpha, dalpha, phi


_TERMS = {'quadratic': quadratic_terms, 'log': log_barrier_terms}


def _inputs(n_joints: int, batch: int, q, dq, x_ref, dx_ref, ddx_ref):
    """(q, dq) as (N, n) and the references as (N, 3); shapes and finiteness checked."""
    out = []
    for name, v, width in (('q', q, n_joints), ('dq', dq, n_joints), ('x_ref', x_ref, 3),
                           ('dx_ref', dx_ref, 3), ('ddx_ref', ddx_ref, 3)):
        a = np.asarray(v, dtype=float)
        if a.ndim == 1:
            a = a[None, :]
        if a.ndim != 2 or a.shape[1] != width or a.shape[0] not in (1, batch):
            raise ShapeError(f'{name} must have shape ({width},) or ({batch}, {width}), got '
                             f'{np.shape(v)}')
        if not np.isfinite(a).all():
            raise NonFiniteInputError(f'{name} must be finite, got {a.tolist()}')
        out.append(np.broadcast_to(a, (batch, width)))
    return out


def _limits(params: ControllerParams, n_joints: int) -> np.ndarray:
    lim = np.asarray(params.effort_limit, dtype=float)
    if lim.size == 1 or lim.size == n_joints:
        return np.broadcast_to(lim.ravel(), (n_joints,)).copy()
    raise ParameterError(f'effort_limit must have one value per joint ({n_joints}), got '
                         f'{lim.tolist()}')


def _diagnostics(x, dx, z, omega, alpha, dalpha, tau_x, tau_raw, W, p_hat, kc, lim, h, dt,
                 max_dt):
    margin = 1.0 - np.abs(x) / kc
    n = x.shape[0]
    return StepDiagnostics(
        x=x, dx=dx, z=z, omega=omega, alpha=alpha, dalpha=dalpha, tau_x=tau_x,
        tau_unsaturated=tau_raw,
        weight_norms=(np.sqrt(np.einsum('nil,nil->ni', W, W)) if W is not None
                      else np.zeros((n, 3))),
        p_hat=p_hat.copy() if p_hat is not None else np.zeros((n, 3)),
        barrier_margin=margin, saturated=(np.abs(tau_raw) > lim).any(axis=-1),
        violation=(margin <= 0.0).any(axis=-1), adapted_dt=np.full(n, h),
        dt_capped=dt > max_dt, shortfall=np.zeros_like(tau_raw))


class AdaptiveNNLaw:
    """The paper's adaptive RBF law (19)-(23) with a quadratic or a log barrier V1.

    Same NN, adaptation, robust term and discretisation as ``IblfController`` (forward Euler
    of (22)-(23) with the previous sample's derivative, capped at max_adaptation_dt); only
    (alpha, dalpha, phi) differ. ``barrier``: 'quadratic' (the ``nn`` law) or 'log' (``blf``).
    """

    def __init__(self, params: ControllerParams, kinematics=None, batch: int = 1,
                 barrier: str = 'quadratic') -> None:
        if barrier not in _TERMS:
            raise ParameterError(f'barrier must be one of {sorted(_TERMS)}, got {barrier!r}')
        self.params = params
        self.kinematics = kinematics or RRPKinematics()
        self.n_joints = int(getattr(self.kinematics, 'n', 3))
        self.batch = batch
        self.barrier = barrier
        self._terms = _TERMS[barrier]
        self.rbf = make_basis(params.nn, self.n_joints)
        self.state = AdaptiveState(params, batch, self.rbf.size)
        self.limit = _limits(params, self.n_joints)
        self.frozen = False

    def set_params(self, params: ControllerParams) -> None:
        """Swap gains at the next sample, keeping the learned weights when the NN is the same."""
        if params.nn != self.params.nn:
            self.rbf = make_basis(params.nn, self.n_joints)
            self.state = AdaptiveState(params, self.batch, self.rbf.size)
        else:
            self.state.params = params
        self.params = params
        self.limit = _limits(params, self.n_joints)

    def reset_adaptation(self) -> None:
        self.state.reset()

    def discard_pending(self) -> None:
        self.state.active[...] = False

    def step(self, q, dq, x_ref, dx_ref, ddx_ref, dt: float):
        p, st = self.params, self.state
        single = np.ndim(q) == 1
        q, dq, xd, dxd, ddxd = _inputs(self.n_joints, self.batch, q, dq, x_ref, dx_ref,
                                       ddx_ref)
        dt = check_dt(dt)
        if (np.abs(xd) >= p.kc).any():
            raise ReferenceError_(f'x_ref {xd.tolist()} leaves the constraint set |x_i| < kc_i = '
                                  f'{p.kc.tolist()}')
        h = min(dt, p.max_adaptation_dt) if dt > 0.0 and not self.frozen else 0.0
        if h > 0.0 and st.active.any():
            a = st.active[:, None]
            hg = np.where(a, h * p.gamma, 0.0)
            st.W *= (1.0 - hg * p.sigma)[:, :, None]                              # (22)
            st.W -= (hg * st.omega)[:, :, None] * st.S[:, None, :]
            st.p_hat += np.where(a, h * st.dp, 0.0)                               # (23)
            np.maximum(st.p_hat, 0.0, out=st.p_hat)

        x, J = self.kinematics.fk_jacobian(q)
        dx = (J @ dq[:, :, None])[:, :, 0]
        z = x - xd                                                               # (4)
        alpha, dalpha, phi = self._terms(x, dx, xd, dxd, ddxd, p.kc, p.kz)
        omega = dx - alpha                                                       # (5)
        Z = np.concatenate([x, dx, alpha, dalpha], axis=-1)
        S = self.rbf(Z, dq) if self.rbf.needs_dq else self.rbf(Z)
        tanh_w = np.tanh(omega / p.delta)
        # (20) with this law's phi: tau_x = -K_w omega - phi + W^T S - p_hat tanh(omega/delta)
        tau_x = -p.kw * omega - phi + (st.W @ S[:, :, None])[:, :, 0] - st.p_hat * tanh_w
        tau_raw = (tau_x[:, None, :] @ J)[:, 0, :]                              # (19)
        tau = np.clip(tau_raw, -self.limit, self.limit)
        diag = _diagnostics(x, dx, z, omega, alpha, dalpha, tau_x, tau_raw, st.W, st.p_hat,
                            p.kc, self.limit, h, dt, p.max_adaptation_dt)
        active = ~(diag.saturated | diag.violation)
        if self.frozen:
            active[:] = False
        st.S, st.omega, st.active = S, omega, active
        st.dp = omega * tanh_w - p.sigma_p * st.p_hat                            # (23)
        if not np.isfinite(tau).all():
            raise NonFiniteInputError(f'internal error: non-finite effort {tau.tolist()}')
        return (tau[0] if single else tau), diag


class _ModelLaw:
    """Shared part of the two laws that know the plant model."""

    def __init__(self, params: ControllerParams, kinematics=None, batch: int = 1,
                 dynamics=None) -> None:
        if dynamics is None:
            raise ParameterError(f'{type(self).__name__} needs the plant model (dynamics=...), '
                                 'got None')
        self.params = params
        self.kinematics = kinematics or RRPKinematics()
        self.n_joints = int(getattr(self.kinematics, 'n', 3))
        self.batch = batch
        self.dynamics = dynamics
        self.limit = _limits(params, self.n_joints)
        self.frozen = False

    def reset_adaptation(self) -> None:     # nothing adapts: the interface of the others
        pass

    def discard_pending(self) -> None:
        pass

    def _finish(self, single, x, dx, z, tau_x, tau_raw, dt):
        tau = np.clip(tau_raw, -self.limit, self.limit)
        zero = np.zeros_like(x)
        diag = _diagnostics(x, dx, z, zero, zero, zero, tau_x, tau_raw, None, None,
                            self.params.kc, self.limit, 0.0, dt, self.params.max_adaptation_dt)
        if not np.isfinite(tau).all():
            raise NonFiniteInputError(f'non-finite effort {tau.tolist()} (singular J or M?)')
        return (tau[0] if single else tau), diag


class TaskPD(_ModelLaw):
    """tau = J^T (-Kp z - Kd (dx - dx_d)) + G(q), Kp = kz kw, Kd = kw (Takegaki-Arimoto)."""

    def step(self, q, dq, x_ref, dx_ref, ddx_ref, dt: float):
        p = self.params
        single = np.ndim(q) == 1
        q, dq, xd, dxd, _ = _inputs(self.n_joints, self.batch, q, dq, x_ref, dx_ref, ddx_ref)
        dt = check_dt(dt)
        x, J = self.kinematics.fk_jacobian(q)
        dx = (J @ dq[:, :, None])[:, :, 0]
        z = x - xd
        f = -p.kz * p.kw * z - p.kw * (dx - dxd)                  # task-space PD force
        tau_raw = (f[:, None, :] @ J)[:, 0, :] + self.dynamics.gravity(q)
        return self._finish(single, x, dx, z, f, tau_raw, dt)


class ComputedTorque(_ModelLaw):
    """Computed torque on the true model: dd z + (kz + kw) dz + kz kw z = 0."""

    # step of the central difference that gives dJ/dt dq = d/ds J(q + s dq) dq at s = 0
    FD_STEP = 1e-6

    def step(self, q, dq, x_ref, dx_ref, ddx_ref, dt: float):
        p, dyn, kin = self.params, self.dynamics, self.kinematics
        single = np.ndim(q) == 1
        q, dq, xd, dxd, ddxd = _inputs(self.n_joints, self.batch, q, dq, x_ref, dx_ref,
                                       ddx_ref)
        dt = check_dt(dt)
        x, J = kin.fk_jacobian(q)
        dx = (J @ dq[:, :, None])[:, :, 0]
        z, dz = x - xd, dx - dxd
        a = ddxd - (p.kz + p.kw) * dz - p.kz * p.kw * z           # commanded ddx
        h = self.FD_STEP
        dJ = (kin.jacobian(q + h * dq) - kin.jacobian(q - h * dq)) / (2.0 * h)
        rhs = a - (dJ @ dq[:, :, None])[:, :, 0]                  # J ddq = a - dJ dq
        if self.n_joints == 3:
            ddq = np.linalg.solve(J, rhs[:, :, None])[:, :, 0]
        else:                                                     # least-norm ddq
            ddq = (np.linalg.pinv(J) @ rhs[:, :, None])[:, :, 0]
        M = dyn.inertia(q)
        tau_raw = ((M @ ddq[:, :, None])[:, :, 0] + (dyn.coriolis(q, dq) @ dq[:, :, None])[:, :, 0]
                   + dyn.gravity(q) + dyn.friction(dq))
        return self._finish(single, x, dx, z, a, tau_raw, dt)


def make_law(name: str, params: ControllerParams, kinematics=None, batch: int = 1,
             dynamics=None):
    """The law ``name`` (one of LAWS) with the step interface of ``IblfController``.

    ``dynamics`` (the plant's model) is used by ``pd`` and ``ctc`` only, and required there.
    """
    if name == 'iblf':
        return IblfController(params, kinematics, batch=batch)
    if name == 'nn':
        return AdaptiveNNLaw(params, kinematics, batch, barrier='quadratic')
    if name == 'blf':
        return AdaptiveNNLaw(params, kinematics, batch, barrier='log')
    if name == 'pd':
        return TaskPD(params, kinematics, batch, dynamics)
    if name == 'ctc':
        return ComputedTorque(params, kinematics, batch, dynamics)
    raise ParameterError(f'law must be one of {list(LAWS)}, got {name!r}')
