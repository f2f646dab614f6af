"""The adaptive NN task-space controller with an iBLF, as a pure, sampled control law.

Symbols (paper -> code): z = x - x_d (4), omega = dx - alpha (5), alpha (13), phi (18),
tau_x (19)-(20), W_hat -> ``W`` (3, l), p_hat (3,), S(Z) the RBF vector, Z = [x, dx, alpha,
dalpha] (12,). The controller knows the kinematics (FK, J) and never the dynamics.

Discretisation (docs/derivations.md): at sample k, tau is computed from the measured (q, dq) and
the reference at t_k and held until the next sample; W and p_hat follow forward Euler with
the measured sample interval, i.e. at sample k they first advance by dt_k = t_k - t_{k-1}
along the derivative computed at sample k-1, then the command is computed.

``step`` takes explicit time (dt) and never reads a clock. All arrays may carry one leading
batch dimension (N robots simulated together); a single robot uses shape (n,) for q, dq (n
joints, the kinematic model's) and (3,) for the reference.
One robot (batch 1: the node, ``simulate``) takes the same expressions on Python floats for
the 3-vectors (several times faster than numpy calls on (1, 3) arrays), and the basis's
scalar path; the arrays path of a batch is the reference it is tested against to 1e-12.

Any arm (issue 13, docs/history.md). The NN and the iBLF live in task space (3 axes), whatever the
joint count n; only the map to the joints depends on the model: tau = J^T tau_x (19) for n = 3, and
for a redundant arm (n > 3)

    tau = J^T tau_x + N tau_0,   N = I - J^T (J J^T + lambda^2 I)^-1 J,
    tau_0 = nullspace_stiffness (posture - q) - nullspace_damping dq,

N the projector of the Jacobian-transpose pseudo-inverse form (Khatib's with the identity for
the unknown inertia): for lambda = 0 it is the orthogonal projector onto the null space of J,
so N tau_0 exerts no task force, f = (J^T)^+ tau. The dynamically consistent projector needs
M(q), which the controller never sees; with this one N tau_0 still accelerates the task
through J M^-1 N tau_0, a bounded disturbance that the robust term and the NN treat as any
other, kept small by soft null-space gains. Damping (a documented damped pseudo-inverse,
Nakamura and Hanafusa's variable form): lambda^2 = DAMPING^2 (1 - (s_min / SINGULAR_SIGMA)^2)
while the smallest singular value s_min of J is below SINGULAR_SIGMA, else 0, so N stays
finite and smooth through a singularity; there ``StepDiagnostics.near_singular`` is set and
the supervisor reports a WARN. J^T tau_x itself needs no inverse and is finite everywhere.

The box may sit anywhere: ``box_center`` c, |x_i - c_i| < kc_i; the iBLF, the brake, the
push back and the NN's position inputs see x - c and x_d - c (c = 0 is the paper's box).

Actuator limits (``saturation``; docs/safety.md; issue 11 in docs/history.md). The paper's law
assumes unlimited effort. Here the command is split into a safety part tau_s = J^T (-phi + brake)
and the tracking rest tau_t; tau_s is realised exactly while it fits the per-joint limits L_j and
tracking is shortened along its own direction by the largest factor the limits allow; while the box
brake or the keep-out wall acts, tracking first loses its components against it
(``yield_to_safety``: the untrained tracking law could otherwise cancel the brake). The brake is a
closed-form safety filter for the box: a square-root barrier on the approach speed, v_i <= sqrt(2 a
(kc_i - |x_i|)) with a = 0.2 min_j L_j / safety_mass (Fisher and Annaswamy, arXiv:2409.19352, for
integrators under input saturation), plus a stiff wall in the last 5 % of each half-width; the same
brake and wall keep the RRP arm off its singular cylinder sqrt(x2^2 + x3^2) = 1.2 l1, where J loses
rank and a task-space law loses its grip, and a joint-speed brake on the revolute joints above 0.8
sqrt(min L) rad/s stops the light arm from spinning up there before the NN has learned a joint-1
disturbance. It needs no model: only the kinematics, the limits and a bound on the mass. Within the
limits and away from the walls the law is the paper's, bit for bit. Adaptation stops while tracking
is shortened (the freeze form of anti-windup, as in the modified-error schemes for adaptive NN
control under saturation), and restarts by itself; with ``adaptation_freeze`` 'brakes' it also
stops while any brake acts (``general``: a fast adaptation otherwise winds W up against the
brakes; docs/safety.md).

Feasibility condition (what zero violations is promised for, and checked by the ``safety``
study): for every joint, |d_j| + max over the box |G_j(q)| <= 0.8 L_j (d the external
disturbance, G gravity with the payload; the other 20 % decelerate the arm), a payload that
keeps the task-space mass below ``safety_mass`` (default 5.5 kg: the RRP arm's largest
task-space mass with 1 kg outside the keep-out cylinder is 5.07 kg), an initial state at
rest inside 0.9 kc and
outside the keep-out cylinder with its wall (r >= 1.5 l1), and a reference inside the box.
Outside it a violation can be unavoidable; then ``StepDiagnostics.shortfall`` (per joint,
>= 0) says how much more effort the safety part asked for than the limit allowed, and
outside the box the push back gives each joint its limit towards the nearest point of the
box.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from . import iblf, saturation
from .errors import (
    ImplausibleInputError,
    NonFiniteInputError,
    ParameterError,
    ReferenceError_,
    ShapeError,
)
from .kinematics import RRPKinematics
from .rbf import RBFParams, make_basis
from .validate import axis_vector, positive_vector

__all__ = ['ControllerParams', 'AdaptiveState', 'StepDiagnostics', 'IblfController',
           'ADAPTATION_FREEZE', 'SINGULAR_SIGMA', 'DAMPING', 'joint_vector', 'nullspace_projector',
           'check_plausible', 'INPUT_NAMES', 'PLAUSIBLE_LIMIT']

# When the adaptation (22)-(23) stops (the freeze form of anti-windup): 'limits' while tracking
# is shortened by the effort limits or the box is violated; 'brakes' also while any brake of
# ``saturation`` acts (the box brake or wall, the keep-out wall, the spin brake), limits or not
ADAPTATION_FREEZE = ('limits', 'brakes')
SINGULAR_SIGMA = 0.03   # [m/rad] below this smallest singular value of J: damped, and a WARN
DAMPING = 0.03          # [m/rad] lambda of the damped pseudo-inverse at s_min = 0


def joint_vector(name: str, value, positive: bool) -> np.ndarray:
    """A per-joint parameter: a non-empty finite vector (> 0 when ``positive``)."""
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ParameterError(f'{name} must be numbers, got {value!r}') from exc
    if arr.ndim != 1 or arr.size == 0:
        raise ParameterError(f'{name} must be a list with one number per joint, got {value!r}')
    if not np.all(np.isfinite(arr)):
        raise ParameterError(f'{name} must be finite, got {arr.tolist()}')
    if positive and np.any(arr <= 0.0):
        raise ParameterError(f'{name} must be > 0 on every joint, got {arr.tolist()}')
    arr.setflags(write=False)
    return arr


def nullspace_projector(J: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N (B, n, n), s_min (B,)): the damped projector of the module docstring, per robot."""
    A = J @ np.swapaxes(J, -1, -2)                                   # J J^T (B, 3, 3)
    smin = np.sqrt(np.maximum(np.linalg.eigvalsh(A)[:, 0], 0.0))
    lam2 = np.where(smin < SINGULAR_SIGMA,
                    DAMPING ** 2 * (1.0 - (smin / SINGULAR_SIGMA) ** 2), 0.0)
    A = A + lam2[:, None, None] * np.eye(3)
    n = J.shape[-1]
    return np.eye(n) - np.swapaxes(J, -1, -2) @ np.linalg.solve(A, J), smin


@dataclass(frozen=True)
class ControllerParams:
    kc: np.ndarray                   # constraint half-widths [m]: |x_i| < kc_i
    kz: np.ndarray                   # kappa_z (13)
    kw: np.ndarray                   # diagonal of K_omega (17)
    gamma: np.ndarray                # Gamma_i (22)
    sigma: np.ndarray                # sigma_i leakage (22)
    sigma_p: np.ndarray              # sigma_p,i leakage (23)
    delta: np.ndarray                # tanh widths (20)
    effort_limit: np.ndarray         # per joint [N m, N m, N]
    p_hat_initial: np.ndarray = field(default_factory=lambda: np.full(3, 0.1))
    weight_initial: float = 0.0
    max_adaptation_dt: float = 0.01  # a longer gap is capped to this [s]
    safety_mass: float = 5.5         # bound on the task-space mass the brake plans with [kg]
    # when (22)-(23) stop: 'limits', while tracking is shortened or the box is violated (the
    # paper's law wherever no limit binds); 'brakes', also while any brake acts (ADAPTATION_FREEZE)
    adaptation_freeze: str = 'limits'
    # no adaptation either while the tracking error ||z|| is at least this [m]; 0: off
    adaptation_max_error: float = 0.0
    nn: RBFParams = field(default_factory=RBFParams)
    box_center: np.ndarray = field(default_factory=lambda: np.zeros(3))  # c [m]
    # the null space of a redundant arm (n > 3 joints); unused for n = 3
    nullspace_stiffness: float = 0.0  # [N m/rad] towards ``posture``
    nullspace_damping: float = 0.0    # [N m s/rad]
    posture: np.ndarray | None = None  # (n,) [rad or m]; None: the centre of the joint limits

    def __post_init__(self) -> None:
        for name in ('kc', 'kz', 'kw', 'gamma', 'delta'):
            object.__setattr__(self, name, positive_vector(name, getattr(self, name)))
        object.__setattr__(self, 'effort_limit', joint_vector('effort_limit',
                                                              self.effort_limit, True))
        object.__setattr__(self, 'box_center', axis_vector('box_center', self.box_center))
        if self.posture is not None:
            object.__setattr__(self, 'posture', joint_vector('posture', self.posture, False))
        for name in ('nullspace_stiffness', 'nullspace_damping'):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0.0):
                raise ParameterError(f'{name} must be a finite number >= 0, got {v!r}')
        for name in ('sigma', 'sigma_p', 'p_hat_initial'):
            object.__setattr__(self, name, positive_vector(name, getattr(self, name),
                                                           allow_zero=True))
        if not np.isfinite(self.weight_initial):
            raise ParameterError(f'weight_initial must be finite, got {self.weight_initial!r}')
        if not (np.isfinite(self.max_adaptation_dt) and self.max_adaptation_dt > 0.0):
            raise ParameterError(f'max_adaptation_dt must be finite and > 0, got '
                                 f'{self.max_adaptation_dt!r}')
        # (22) by forward Euler multiplies W by 1 - h Gamma sigma each step (h up to
        # max_adaptation_dt): from 2 on, the leakage alone makes W grow without bound
        euler = self.max_adaptation_dt * self.gamma * self.sigma
        if np.any(euler >= 2.0):
            raise ParameterError(f'gamma * sigma * max_adaptation_dt must be < 2 on every axis '
                                 f'(forward Euler of (22) is unstable otherwise), got '
                                 f'{euler.tolist()} from gamma={self.gamma.tolist()}, sigma='
                                 f'{self.sigma.tolist()}, max_adaptation_dt='
                                 f'{self.max_adaptation_dt!r}')
        if not isinstance(self.nn, RBFParams):
            raise ParameterError(f'nn must be RBFParams, got {type(self.nn).__name__}')
        v = self.adaptation_max_error
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0.0):
            raise ParameterError(f'adaptation_max_error must be a finite number >= 0 [m], '
                                 f'got {v!r}')
        if self.nn.basis == 'regressor_shared' and not (
                np.all(self.gamma == self.gamma[0]) and np.all(self.sigma == self.sigma[0])):
            # here, not only in IblfController: the compiled step (engine.c) would adapt three
            # thetas without a word, and a live set would be refused only inside the sample
            raise ParameterError(f'nn.basis {self.nn.basis} adapts one parameter vector for '
                                 f'every axis: gamma and sigma must be the same on all three, '
                                 f'got gamma {self.gamma.tolist()}, sigma '
                                 f'{self.sigma.tolist()}')
        if not (isinstance(self.adaptation_freeze, str)
                and self.adaptation_freeze in ADAPTATION_FREEZE):
            raise ParameterError(f'adaptation_freeze must be one of '
                                 f'{", ".join(map(repr, ADAPTATION_FREEZE))}, got '
                                 f'{self.adaptation_freeze!r}')


class AdaptiveState:
    """Mutable adaptive state: W (N, 3, l), p_hat (N, 3) and what the pending Euler step needs.

    The derivative of (22) at the previous sample is kept in factored form, S (N, l) (or
    (N, 3, l), an S_i per axis: ``per_axis``; ``shared``: one parameter vector, the axes'
    terms summed) and omega (N, 3) with a per-robot ``active`` flag:
    W_dot = -Gamma (omega S^T + sigma W), where W is still the previous sample's W when the
    step is taken.
    """

    def __init__(self, params: ControllerParams, batch: int, features: int | None = None) -> None:
        self.params = params
        self.batch = batch
        # l, the length of S: nn.nodes for the RBF basis; the law's basis size otherwise
        self.features = params.nn.nodes if features is None else int(features)
        # a per-axis basis (nn.regressor_axes: per_axis) gives each axis its own S_i: S (N, 3, l)
        self.per_axis = False
        # ... and with one parameter vector theta for every axis (nn.basis regressor_shared):
        # every row of W is theta, each axis's S_i omega_i drives it: W_i -= h Gamma sum_j
        self.shared = False
        self.reset()

    def reset(self) -> None:
        p, n, l_ = self.params, self.batch, self.features
        self.W = np.full((n, 3, l_), float(p.weight_initial))
        self.p_hat = np.tile(p.p_hat_initial, (n, 1))
        self.S = np.zeros((n, 3, l_) if self.per_axis else (n, l_))   # S at the previous sample
        self.omega = np.zeros((n, 3))           # omega at the previous sample
        self.dp = np.zeros_like(self.p_hat)     # p_hat_dot at the previous sample (23)
        self.active = np.zeros(n, dtype=bool)   # adapt at the next step?

    def pending_dW(self) -> np.ndarray:
        """W_dot of (22) that the next step will integrate (zero where inactive)."""
        p = self.params
        S = self.S if self.S.ndim == 3 else self.S[:, None, :]
        g = self.omega[:, :, None] * S
        if self.shared:
            g = np.broadcast_to(g.sum(axis=1, keepdims=True), g.shape)
        dW = -p.gamma[:, None] * (g + p.sigma[:, None] * self.W)
        return np.where(self.active[:, None, None], dW, 0.0)


@dataclass(frozen=True)
class StepDiagnostics:
    """Everything a step computed, for monitoring and analysis. Shapes (N, 3) or (N,)."""
    x: np.ndarray
    dx: np.ndarray
    z: np.ndarray
    omega: np.ndarray
    alpha: np.ndarray
    dalpha: np.ndarray
    tau_x: np.ndarray
    tau_unsaturated: np.ndarray
    weight_norms: np.ndarray
    p_hat: np.ndarray
    barrier_margin: np.ndarray       # 1 - |x_i| / kc_i
    saturated: np.ndarray            # bool (N,): tracking got less than it asked (limits)
    violation: np.ndarray            # bool (N,): some |x_i| >= kc_i; push-back applied
    adapted_dt: np.ndarray           # the adaptation step actually taken [s], (N,)
    dt_capped: bool                  # the gap exceeded max_adaptation_dt
    # (N, 3) >= 0 [N m, N m, N]: per joint, how much more effort the safety part (barrier
    # and brake) asked for than effort_limit allows; 0 while the box is within reach
    shortfall: np.ndarray | None = None
    # (N,) smallest singular value of J [m/rad] and s_min < SINGULAR_SIGMA; None for the RRP
    # model (its singular cylinder is kept out by ``saturation``, and no inverse is taken)
    singular_value: np.ndarray | None = None
    near_singular: np.ndarray | None = None


class IblfController:
    """Sampled iBLF-NN controller. ``step`` -> (tau, diagnostics)."""

    def __init__(self, params: ControllerParams, kinematics=None, batch: int = 1) -> None:
        self.kinematics = kinematics or RRPKinematics()
        self.batch = batch
        kin = self.kinematics
        self.n_joints = int(kin.n)
        if self.n_joints < 3:
            raise ParameterError(f'the model has {self.n_joints} joints '
                                 f'{list(kin.joint_names)}: a task space of 3 axes needs at '
                                 'least 3')
        self._rrp = getattr(kin, 'guards', None) == 'rrp'
        self._revolute = np.asarray(kin.revolute, dtype=bool)
        self._set(params)
        self.state = self._new_state(params)
        self.frozen = False

    def _new_state(self, params: ControllerParams) -> AdaptiveState:
        st = AdaptiveState(params, self.batch, self.rbf.size)
        if getattr(self.rbf, 'per_axis', False):
            st.per_axis = True
            st.shared = bool(getattr(self.rbf, 'shared', False))
            st.reset()
        return st

    def _set(self, params: ControllerParams) -> None:
        self.params = params
        self.rbf = make_basis(params.nn, self.n_joints, self.kinematics)  # any nn.basis
        self._one_basis = hasattr(self.rbf, 'one')          # S of one robot from floats
        self._lists(params)

    def _check_joints(self, params: ControllerParams) -> None:
        n, names = self.n_joints, list(self.kinematics.joint_names)
        for name in ('effort_limit', 'posture'):
            v = getattr(params, name)
            if v is not None and v.size != n:
                raise ParameterError(f'{name} has {v.size} entries, expected one per joint of '
                                     f'the model: {n} ({", ".join(names)})')

    def _posture(self, params: ControllerParams) -> np.ndarray:
        if params.posture is not None:
            return params.posture
        lim = getattr(self.kinematics, 'position_limits', None)
        return np.zeros(self.n_joints) if lim is None else 0.5 * (lim[0] + lim[1])

    def _lists(self, params: ControllerParams) -> None:
        self._check_joints(params)
        self._center = params.box_center
        self._centred = bool(np.any(params.box_center != 0.0))
        self._q0 = self._posture(params)
        self._kc_list = params.kc.tolist()
        self._kz_list = params.kz.tolist()
        self._kw_list = params.kw.tolist()
        self._gamma_list = params.gamma.tolist()
        self._sigma_list = params.sigma.tolist()
        self._sigma_p_list = params.sigma_p.tolist()
        self._delta_list = params.delta.tolist()
        self._center_list = params.box_center.tolist()
        self._brake = saturation.brake_parameters(params.effort_limit, params.safety_mass,
                                                  params.kc)
        if self._rrp:
            self._keep_out = saturation.keep_out_parameters(
                params.effort_limit, params.safety_mass, self.kinematics.l1)
            self._spin = saturation.spin_speed(params.effort_limit)
        else:                            # the RRP guards are for the RRP arm only
            self._keep_out = self._spin = None
        self._lim_list = params.effort_limit.tolist()
        self._freeze_brakes = params.adaptation_freeze == 'brakes'
        self._max_error = float(params.adaptation_max_error)

    def set_params(self, params: ControllerParams) -> None:
        """Swap gains at the next sample, keeping the learned weights when the NN is the same."""
        if params.nn != self.params.nn:
            self._set(params)
            self.state = self._new_state(params)
        else:           # (one theta's equal gains: checked by ControllerParams)
            self.params = params
            self.state.params = params
            self._lists(params)

    def reset_adaptation(self) -> None:
        self.state.reset()

    def discard_pending(self) -> None:
        """Drop the pending adaptation step (a fault: nothing integrates across it)."""
        self.state.active[...] = False

    def step(self, q, dq, x_ref, dx_ref, ddx_ref, dt: float):
        """One control sample. Returns (tau, StepDiagnostics); tau has q's shape.

        dt is the measured interval since the previous sample: dt <= 0 means no adaptation
        step, and a dt above ``max_adaptation_dt`` is capped to it.
        """
        p = self.params
        single = np.ndim(q) == 1
        q, dq, xd, dxd, ddxd = self._inputs(q, dq, x_ref, dx_ref, ddx_ref)
        dt = check_dt(dt)
        kc = p.kc
        c = self._center
        xdr = xd - c if self._centred else xd           # the reference seen from the centre
        if self.batch == 1:             # one robot: on floats (xdr is finite: _inputs)
            xdrl = xdr[0].tolist()
            outside = any(abs(a) >= k for a, k in zip(xdrl, self._kc_list))
        else:
            outside = (np.abs(xdr) >= kc).any()
        if outside:
            box = (f'|x_i - c_i| < kc_i = {kc.tolist()}, c = {c.tolist()}' if self._centred
                   else f'|x_i| < kc_i = {kc.tolist()}')
            raise ReferenceError_(f'x_ref {xd.tolist()} leaves the constraint set {box}')
        st = self.state

        # forward Euler of (22)-(23) over the measured interval, with the derivative of the
        # previous sample; no step when dt <= 0 (stamps not increasing)
        h = min(dt, p.max_adaptation_dt) if dt > 0.0 and not self.frozen else 0.0
        if h > 0.0 and st.active.any():
            # (22) W += h W_dot = W (1 - h Gamma sigma) - h Gamma omega S^T, in place
            if self.batch == 1:         # one robot (active): the same on floats
                hg = [h * g for g in self._gamma_list]
                W0 = st.W[0]
                leak = [1.0 - a * s for a, s in zip(hg, self._sigma_list)]
                if leak[0] == leak[1] == leak[2]:       # the presets: one factor, no array
                    W0 *= leak[0]
                else:
                    W0 *= np.array(leak)[:, None]
                hw = [a * o for a, o in zip(hg, st.omega[0].tolist())]
                if st.shared:           # one theta: W_i -= h Gamma sum_j omega_j S_j
                    W0 -= np.multiply.outer(hg, np.dot(st.omega[0], st.S[0]))
                elif st.per_axis:       # S_i per axis: W_i -= h Gamma_i omega_i S_i
                    W0 -= np.array(hw)[:, None] * st.S[0]
                else:
                    W0 -= np.multiply.outer(hw, st.S[0])
                st.p_hat[0] = [max(v + h * d, 0.0) for v, d in zip(            # (23), >= 0
                    st.p_hat[0].tolist(), st.dp[0].tolist())]
            else:
                a = st.active[:, None]
                hg = np.where(a, h * p.gamma, 0.0)                                # (N, 3)
                st.W *= (1.0 - hg * p.sigma)[:, :, None]
                if st.shared:
                    st.W -= hg[:, :, None] * np.einsum('ni,nil->nl', st.omega, st.S)[:, None]
                else:
                    st.W -= (hg * st.omega)[:, :, None] * (st.S if st.per_axis
                                                            else st.S[:, None, :])
                st.p_hat += np.where(a, h * st.dp, 0.0)                           # (23)
                np.maximum(st.p_hat, 0.0, out=st.p_hat)  # p_hat estimates a bound: keep >= 0

        x, J = self.kinematics.fk_jacobian(q)
        if self.batch == 1:
            # one robot: the same expressions on floats, axis by axis (several times faster
            # than numpy calls on (1, 3) arrays); the batched branch below is the reference
            Jl, dql, xl = J[0].tolist(), dq[0].tolist(), x[0].tolist()
            dxl = [_dot(r, dql) for r in Jl]
            xrl = [a - b for a, b in zip(xl, self._center_list)] if self._centred else xl
            marg = [1.0 - abs(a) / k for a, k in zip(xrl, self._kc_list)]
            any_violation = min(marg) <= 0.0
            xsl = ([0.0 if m <= 0.0 else a for a, m in zip(xrl, marg)] if any_violation
                   else xrl)                                          # keep the law finite
            al, dal, phil = zip(*[iblf.axis_terms_one(*v) for v in zip(
                xsl, dxl, xdrl, dxd[0].tolist(), ddxd[0].tolist(),
                self._kc_list, self._kz_list)])                                # (13), (18)
            oml = [a - b for a, b in zip(dxl, al)]                                   # (5)
            rows = np.array([xrl, dxl, al, dal, marg, phil, oml,
                             [a - b for a, b in zip(xl, xd[0].tolist())]])          # (4)
            xr, dx, alpha, dalpha, margin, phi, omega, z = rows[:, None, :]
            Z = rows[:4].reshape(1, 12)
            violated_axes = margin <= 0.0 if any_violation else None   # read only then
            violation = np.array([any_violation])
        else:
            dx = (J @ dq[:, :, None])[:, :, 0]
            xr = x - c if self._centred else x          # the position seen from the centre
            margin = 1.0 - np.abs(xr) / kc
            violated_axes = margin <= 0.0
            violation = violated_axes.any(axis=-1)
            any_violation = violation.any()
            xs = np.where(violated_axes, 0.0, xr) if any_violation else xr  # keep it finite
            z = x - xd                                                               # (4)
            alpha, dalpha, phi = iblf.axis_terms(xs, dx, xdr, dxd, ddxd, kc, p.kz)   # (13), (18)
            omega = dx - alpha                                                       # (5)
            Z = np.concatenate([xr, dx, alpha, dalpha], axis=-1)
        if getattr(self.rbf, 'needs_q', False):     # the regressor basis: J^-T Y(q, dq, ...)
            S = self.rbf(Z, dq, q, J)
        elif self.batch == 1 and self._one_basis:   # the structured basis from the floats
            S = self.rbf.one([*xrl, *dxl, *al, *dal], dql)[None]                  # (1, l)
        else:
            S = self.rbf(Z, dq) if self.rbf.needs_dq else self.rbf(Z)               # (N, l)
        # (20) tau_x = -K_w omega - phi + W^T S - p_hat * tanh(omega / delta)
        if self.batch == 1:
            twl = [math.tanh(o / d) for o, d in zip(oml, self._delta_list)]
            txl = [-k * o - f + w - ph * t for k, o, f, w, ph, t in zip(
                self._kw_list, oml, phil,
                (np.dot(st.W[0], S[0]) if S.ndim == 2 else _w_dot_s(st.W, S)[0]).tolist(),
                st.p_hat[0].tolist(), twl)]
            trl = [_dot(col, txl) for col in zip(*Jl)]                # (19) tau = J^T tau_x
            if self.n_joints == 3:
                tanh_w, tau_x, tau_raw = np.array([twl, txl, trl])[:, None, :]
            else:
                tanh_w, tau_x = np.array([twl, txl])[:, None, :]
                tau_raw = np.array([trl])
        else:
            tanh_w = np.tanh(omega / p.delta)
            tau_x = -p.kw * omega - phi + _w_dot_s(st.W, S) - st.p_hat * tanh_w
            tau_raw = (tau_x[:, None, :] @ J)[:, 0, :]                 # (19) tau = J^T tau_x
        smin = near = None
        tau_ns = 0.0
        if not self._rrp:
            if self.n_joints > 3:
                # redundant: the posture term in the (damped) null space of J
                Nproj, smin = nullspace_projector(J)
                tau0 = p.nullspace_stiffness * (self._q0 - q) - p.nullspace_damping * dq
                tau_ns = (Nproj @ tau0[:, :, None])[:, :, 0]
                tau_raw = tau_raw + tau_ns
            else:
                smin = np.sqrt(np.maximum(np.linalg.eigvalsh(
                    J @ np.swapaxes(J, -1, -2))[:, 0], 0.0))
            near = smin < SINGULAR_SIGMA
        tau_nominal = tau_raw

        lim = p.effort_limit
        # barrier first under the effort limits (see ``saturation``): the safety force,
        # f_s = -phi + brake, is realised exactly while it fits; tracking gets what is left
        quiet = self.batch == 1 and not any_violation and not saturation.any_active_one(
            xrl, dxl, dql, tau_raw[0].tolist(), self._kc_list, self._lim_list, self._brake,
            self._keep_out, self._spin, x_abs=xl if self._centred else None)
        if quiet:
            # one robot, nothing binds and no brake acts: the paper's law
            pick = over = braking = np.zeros(1, dtype=bool)
        else:
            box = saturation.brake_force(xr, dx, kc, *self._brake)
            if self._rrp:
                keep = saturation.keep_out_force(x, dx, *self._keep_out)
                brake = box + keep
                spin = saturation.spin_brake(dq, _REVOLUTE, self._spin)
            else:
                brake, keep = box, None
                spin = np.zeros_like(dq)
            over = (np.abs(tau_raw) > lim).any(axis=-1)
            braking = (brake != 0.0).any(axis=-1) | (spin != 0.0).any(axis=-1)
            pick = over | braking
        if not quiet and (pick.any() or any_violation):
            f_s = brake - phi
            tau_s = (f_s[:, None, :] @ J)[:, 0, :] + spin
            f_t = saturation.yield_to_safety(tau_x + phi, box, keep)
            tau_t = (f_t[:, None, :] @ J)[:, 0, :] + tau_ns
            tau_a, sigma, shortfall = saturation.allocate(tau_s, tau_t, lim)
            tau_raw = np.where(pick[:, None], tau_a, tau_raw)
            shortfall = np.where((pick | violation)[:, None], shortfall, 0.0)
            over = over | (sigma < 1.0)
            if any_violation:
                # outside the barrier the iBLF is undefined: push back inside along
                # -sign(x_i) on the violated axes, each joint at its own limit
                v = violation[:, None]
                tau_raw = np.where(v, saturation.push_back(J, xr, kc, lim), tau_raw)
                tau_x = np.where(v, np.where(violated_axes, -np.sign(xr), 0.0), tau_x)
        else:
            shortfall = np.zeros(tau_raw.shape)

        # quiet: |tau_raw| <= lim on every joint (any_active_one), so the clip is the identity
        tau = tau_raw.copy() if quiet else np.minimum(np.maximum(tau_raw, -lim), lim)
        saturated = over

        # pending derivatives of (22)-(23); none while saturated (anti-windup), violated or
        # frozen, and with adaptation_freeze 'brakes' none while a brake acts
        stop = (saturated | braking) if self._freeze_brakes else saturated
        if self._max_error > 0.0:       # ... and none while ||z|| >= adaptation_max_error
            if self.batch == 1:         # floats on the node's one-robot path (engine.c's order)
                z0, z1, z2 = z[0].tolist()
                far = np.array([math.sqrt(z0 * z0 + z1 * z1 + z2 * z2) >= self._max_error])
            else:
                far = np.sqrt(np.sum(z * z, axis=-1)) >= self._max_error
            stop = stop | far
        if self.batch == 1:             # one robot: the same on floats
            active = np.array([not (self.frozen or stop[0] or violation[0])])
            st.dp = np.array([[o * t - sp * ph for o, t, sp, ph in zip(                 # (23)
                oml, twl, self._sigma_p_list, st.p_hat[0].tolist())]])
        else:
            active = ~(stop | violation)
            if self.frozen:
                active[:] = False
            st.dp = omega * tanh_w - p.sigma_p * st.p_hat                          # (23)
        st.S, st.omega, st.active = S, omega, active                              # for (22)

        diag = StepDiagnostics(
            x=x, dx=dx, z=z, omega=omega, alpha=alpha, dalpha=dalpha, tau_x=tau_x,
            tau_unsaturated=tau_nominal,
            weight_norms=_weight_norms(st.W),
            p_hat=st.p_hat.copy(), barrier_margin=margin, saturated=saturated,
            violation=violation,
            adapted_dt=np.array([h]) if self.batch == 1 else np.full(self.batch, h),
            dt_capped=dt > p.max_adaptation_dt, shortfall=shortfall, singular_value=smin,
            near_singular=near)
        # cannot happen by construction; never publish NaN (quiet, 3 joints: tau is trl;
        # a redundant arm adds the null-space term to it)
        if not (all(map(math.isfinite, trl)) if quiet and self.n_joints == 3
                else np.isfinite(tau).all()):
            raise NonFiniteInputError(f'internal error: non-finite effort {tau.tolist()}')
        return (tau[0] if single else tau), diag

    def _inputs(self, *values):
        """(q, dq, x_ref, dx_ref, ddx_ref) as arrays (N, n) and (N, 3), checked for shape and
        finiteness; for n = 3 one stacked array (5, N, 3)."""
        if self.n_joints != 3:
            return (*self._stack(values[:2], INPUT_NAMES[:2], self.n_joints),
                    *self._stack(values[2:], INPUT_NAMES[2:], 3))
        try:
            arr = np.array(values, dtype=float)              # the common case: five (3,)
        except ValueError:
            arr = None
        if arr is None or arr.shape != (5, 3):
            return self._stack(values, INPUT_NAMES, 3)
        arr = arr[:, None, :]
        if self.batch != 1:
            arr = np.broadcast_to(arr, (5, self.batch, 3))
        check_plausible(arr, INPUT_NAMES)
        return arr

    def _stack(self, values, names, width: int) -> np.ndarray:
        n = self.batch
        try:
            arr = np.array(np.broadcast_arrays(*values), dtype=float)
        except ValueError:
            arr = None
        if arr is None or arr.shape[-1] != width or arr.ndim not in (2, 3) or \
                (arr.ndim == 3 and arr.shape[1] not in (1, n)):
            shapes = [np.shape(v) for v in values]
            raise ShapeError(f'{", ".join(names)} must each have shape ({width},) or '
                             f'({n}, {width}), got {shapes}')
        if arr.ndim == 2:
            arr = arr[:, None, :]
        if arr.shape[1] != n:
            arr = np.broadcast_to(arr, (len(values), n, width))
        check_plausible(arr, names)
        return arr


def _dot(a, b) -> float:
    """sum_j a_j b_j on floats, left to right."""
    acc = 0.0
    for u, v in zip(a, b):
        acc += u * v
    return acc


def _w_dot_s(W: np.ndarray, S: np.ndarray) -> np.ndarray:
    """W^T S per axis (N, 3) for W (N, 3, l), S (N, l) (or W_i^T S_i for a per-axis S
    (N, 3, l)); one robot: one BLAS product."""
    if S.ndim == 3:
        return np.einsum('nil,nil->ni', W, S)
    if W.shape[0] == 1:
        return np.dot(W[0], S[0])[None]
    return (W @ S[:, :, None])[:, :, 0]


_VECDOT = getattr(np, 'vecdot', None)     # numpy >= 2.0 (python3-numpy of Noble: 1.26)


def _weight_norms(W: np.ndarray) -> np.ndarray:
    """|W_i| per robot and axis (N, 3) of W (N, 3, l). One robot with a large basis (the
    structured one): ``np.vecdot`` (numpy >= 2), else a BLAS dot per axis; either a fraction
    of einsum's time at l ~ 7000."""
    if W.shape[0] == 1 and W.shape[2] > 1000:
        if _VECDOT is not None:                      # numpy >= 2: one call, half the time
            return np.sqrt(_VECDOT(W, W))
        return np.sqrt([[np.dot(r, r) for r in W[0]]])
    return np.sqrt(np.einsum('nil,nil->ni', W, W))


def check_dt(dt) -> float:
    """dt as a float, or NonFiniteInputError naming what was given."""
    try:
        dt = float(dt)
    except (TypeError, ValueError):
        raise NonFiniteInputError(f'dt must be a number, got {dt!r}') from None
    if not math.isfinite(dt):
        raise NonFiniteInputError(f'dt must be finite, got {dt!r}')
    return dt


def check_plausible(arr: np.ndarray, names) -> None:
    """Each of the stacked inputs finite and within +-PLAUSIBLE_LIMIT, else an error
    naming the input and its values."""
    if not np.abs(arr).max() < PLAUSIBLE_LIMIT:       # also catches NaN (max is NaN)
        for name, a in zip(names, arr):
            if not np.isfinite(a).all():
                raise NonFiniteInputError(f'{name} must be finite, got {a.tolist()}')
            if not (np.abs(a) < PLAUSIBLE_LIMIT).all():
                raise ImplausibleInputError(f'{name} must be within +-{PLAUSIBLE_LIMIT:g}, '
                                            f'got {a.tolist()}')


# beyond this no joint, velocity or reference is physical, and the law would overflow
PLAUSIBLE_LIMIT = 1e6
INPUT_NAMES = ('q', 'dq', 'x_ref', 'dx_ref', 'ddx_ref')
_REVOLUTE = np.array([True, True, False])      # the RRP arm: q1, q2 revolute, q3 prismatic
