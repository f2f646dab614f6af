"""The random draws of the offline studies: initial states, payloads and disturbances.

``sample_initial_states`` (montecarlo, and under the safety and study draws): at rest, for the
RRP arm x uniform in fill kc and q by its inverse kinematics; for a URDF model x uniform in
box_center + fill kc and q by a damped least-squares IK from the scenario's initial
configuration perturbed by U(-0.3, 0.3) rad per joint, kept when it converged, lies inside the
joint limits (``kin.position_limits``, 0.05 rad clear of each) and is well conditioned
(smallest singular value of the 3 x n position Jacobian >= ``SIGMA_MIN`` = 0.05 m/rad; the
controller damps its null space below 0.03).

``draw_feasible`` (safety, study): those states inside 0.9 kc, payloads U(0, 1) kg and per run
a constant or step disturbance within the feasibility bound ``disturbance_bound`` = 0.8 L_j -
max over the box |G_j|; ``draw_sweep`` (safety): a constant disturbance on one joint at given
load ratios; ``step_disturbance`` turns the drawn d, t_on, t_off into the callable
``simulate_batch`` takes. ``with_limits`` puts effort limits and noise on a scenario.

max over the box |G_j| is closed-form for the RRP arm. For a URDF model it is sampled:
``GRAVITY_SAMPLES`` = 4000 configurations uniform within the joint limits whose tip lies in
the box (rejection sampling, a fixed seed), G_j = G0_j + m G1_j linear in the payload m (a
point mass at the tip), the maximum over the samples times ``GRAVITY_SAFETY`` = 1.1 plus
1e-6 N m. A sample's maximum is a lower bound of the true one; on the Panda 4000 samples came
within 4 % of the maximum over 60000 (joints 2-7), hence the factor.
"""

from __future__ import annotations

import json

import numpy as np

from ibnlf_ros.core.errors import ScenarioError
from ibnlf_ros.core.kinematics import RRPKinematics
from ibnlf_ros.scenario import Scenario
from sim_plant.config import PlantConfig

__all__ = ['SIGMA_MIN', 'FEASIBLE_FRACTION', 'GRAVITY_SAMPLES', 'GRAVITY_SAFETY',
           'DEFAULT_LIMIT', 'sample_initial_states', 'sample_urdf_configurations', 'is_rrp',
           'gravity_samples', 'gravity_bound', 'disturbance_bound', 'with_limits',
           'draw_feasible', 'step_disturbance', 'sweep_joint', 'draw_sweep', 'SWEEP_ONSET']

SIGMA_MIN = 0.05          # [m/rad] smallest singular value of J a URDF draw must have
LIMIT_MARGIN = 0.05       # [rad or m] a URDF draw stays this far inside each joint limit
SEED_SPREAD = 0.3         # [rad] the IK starts from q(0) + U(-this, this) per joint



def sample_initial_states(sc: Scenario, n: int, seed: int = 0, fill: float = 0.9,
                          max_payload: float = 0.5):
    """(q0 (n, joints), payloads (n,), x0 (n, 3)): positions uniform in fill * kc about
    box_center, reachable, at rest. See the module docstring for the URDF draws."""
    rng = np.random.default_rng(seed)
    kc = sc.controller_params.kc
    cfg = PlantConfig(sc.plant)
    if cfg.model != 'rrp' or sc.controller['robot'] != 'rrp':
        q0, x0 = sample_urdf_configurations(sc, n, rng, fill)
        return q0, rng.uniform(0.0, max_payload, n), x0
    kin = RRPKinematics(cfg.dynamics.l1)
    out = []
    while len(out) < n:
        x = rng.uniform(-fill * kc, fill * kc)
        # stay clear of the unreachable cylinder and of the singularity at sin q2 = 0
        if x[1] ** 2 + x[2] ** 2 < (1.5 * kin.l1) ** 2:
            continue
        out.append(x)
    x0 = np.array(out)
    return kin.ik(x0), rng.uniform(0.0, max_payload, n), x0


def _limits(sc: Scenario, kin) -> tuple[np.ndarray, np.ndarray]:
    if kin.position_limits is None:
        raise ScenarioError(f'scenario {sc.name}: the model gives no position limit for every '
                            f'joint of {list(kin.joint_names)}; the initial states are drawn '
                            'inside them (give each joint <limit lower upper> in the URDF)')
    lo, hi = (np.asarray(v, dtype=float) for v in kin.position_limits)
    m = np.minimum(LIMIT_MARGIN, 0.25 * (hi - lo))
    return lo + m, hi - m


def _ik(kin, q, x_target, iters: int = 60, lam: float = 1e-3, lo=None, hi=None):
    """Damped least squares towards x_target from q (both batched); (q, residual [m])."""
    for _ in range(iters):
        x, J = kin.fk_jacobian(q)
        e = x_target - x
        JJt = J @ np.swapaxes(J, -1, -2) + lam * np.eye(3)
        step = (np.swapaxes(J, -1, -2) @ np.linalg.solve(JJt, e[..., None]))[..., 0]
        q = np.clip(q + step, lo, hi)
    x = kin.fk(q)
    return q, np.linalg.norm(x - x_target, axis=-1)


def sample_urdf_configurations(sc: Scenario, n: int, rng, fill: float = 0.9,
                               batch: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """(q (n, joints), x = fk(q) (n, 3)): x uniform in box_center + fill kc, q by IK from
    the scenario's q(0) perturbed, within the limits, sigma_min(J) >= SIGMA_MIN."""
    kin = sc.kinematics
    p = sc.controller_params
    c, kc = p.box_center, p.kc
    lo, hi = _limits(sc, kin)
    q_init = np.asarray(PlantConfig(sc.plant).initial_state()[0], dtype=float)
    if q_init.shape != (kin.n,):
        raise ScenarioError(f'scenario {sc.name}: initial_position has {q_init.size} entries, '
                            f'expected one per joint ({kin.n})')
    qs, xs = [], []
    tries = 0
    while len(qs) < n:
        tries += batch
        if tries > 200 * max(n, batch):
            raise ScenarioError(
                f'scenario {sc.name}: found {len(qs)} of {n} initial configurations with the '
                f'tip inside box_center + {fill:g} kc, within the joint limits and sigma_min(J)'
                f' >= {SIGMA_MIN:g} m/rad in {tries} tries; expected a box the arm reaches '
                f'around q(0) = {q_init.tolist()}')
        x_t = rng.uniform(c - fill * kc, c + fill * kc, (batch, 3))
        q = np.clip(q_init + rng.uniform(-SEED_SPREAD, SEED_SPREAD, (batch, kin.n)), lo, hi)
        q, res = _ik(kin, q, x_t, lo=lo, hi=hi)
        sv = np.linalg.svd(kin.jacobian(q), compute_uv=False)[:, -1]
        ok = (res < 1e-6) & (sv >= SIGMA_MIN)
        for i in np.flatnonzero(ok):
            if len(qs) < n:
                qs.append(q[i])
                xs.append(x_t[i])
    q = np.array(qs)
    return q, kin.fk(q)


FEASIBLE_FRACTION = 0.8     # |d_j| + max |G_j| <= 0.8 L_j: 20 % of each limit kept to brake
GRAVITY_SAMPLES = 4000      # in-box configurations the URDF gravity bound is the maximum of
GRAVITY_SAFETY = 1.1        # ... times this (a sampled maximum is a lower bound)
DEFAULT_LIMIT = 100.0       # --limit of the RRP arm; a URDF model keeps its own limits



def is_rrp(sc: Scenario) -> bool:
    """True for the hand-written RRP arm on both sides (controller and plant)."""
    return sc.controller.get('robot', 'rrp') == 'rrp' and sc.plant.get('model', 'rrp') == 'rrp'


_GRAVITY: dict = {}
_GRAVITY_KEPT = 8           # cached sample sets (a study's scenario, its sweep's, ...)
# what the samples and G do not depend on: a study and its sweep differ only in these
_NOT_GRAVITY = ('noise_position_std', 'noise_velocity_std', 'noise_seed', 'disturbance',
                'disturbance_start')
# what the samples do depend on besides the plant: the controller's kinematic model
_KINEMATICS = ('robot', 'robot_description', 'robot_description_file', 'base_frame',
               'tip_frame', 'joints')


def gravity_samples(sc: Scenario, samples: int = GRAVITY_SAMPLES, seed: int = 20260113):
    """(q (S, n), G0 (S, n), G1 (S, n)) of a URDF plant: S configurations uniform within the
    joint limits with the tip inside the box, gravity G0 without payload and G1 per kg of
    payload at the tip (G = G0 + m G1). Cached per controller model, plant (its noise and
    disturbance aside), box and sample count."""
    p = sc.controller_params
    model = {k: sc.controller.get(k) for k in _KINEMATICS}
    plant = {k: v for k, v in sc.plant.items() if k not in _NOT_GRAVITY}
    key = json.dumps([model, plant, p.kc.tolist(), p.box_center.tolist(), samples, seed],
                     sort_keys=True, default=str)
    if key in _GRAVITY:
        return _GRAVITY[key]
    kin = sc.kinematics
    if kin.position_limits is None:
        raise ScenarioError(f'scenario {sc.name}: the gravity bound samples the joint limits, '
                            f'and the model gives none for every joint of '
                            f'{list(kin.joint_names)}')
    lo, hi = kin.position_limits
    rng = np.random.default_rng(seed)
    found, tried = [], 0
    while sum(len(f) for f in found) < samples:
        if tried > 1000 * samples:
            raise ScenarioError(f'scenario {sc.name}: {sum(len(f) for f in found)} of {samples} '
                                f'configurations within the joint limits put the tip in the '
                                f'box in {tried} tries; expected a box the arm reaches')
        q = rng.uniform(lo, hi, (4096, kin.n))
        tried += len(q)
        x = kin.fk(q)
        found.append(q[np.all(np.abs(x - p.box_center) < p.kc, axis=1)])
    q = np.concatenate(found)[:samples]
    cfg = PlantConfig(sc.plant)
    G0 = cfg.make_dynamics(0.0).gravity(q)
    G1 = cfg.make_dynamics(1.0).gravity(q) - G0
    while len(_GRAVITY) >= _GRAVITY_KEPT:
        del _GRAVITY[next(iter(_GRAVITY))]          # the oldest
    _GRAVITY[key] = (q, G0, G1)
    return _GRAVITY[key]


def gravity_bound(sc: Scenario, payload) -> np.ndarray:
    """max over the box |G_j(q)| per joint, (N, n), for payloads (N,).

    RRP arm [N m, N m, N]: G = [0, -m3 g q3 sin q2, m3 g cos q2] (docs/derivations.md). By the IK,
    q3 sin q2 = b = sqrt(x2^2 + x3^2 - l1^2) <= sqrt(kc2^2 + kc3^2 - l1^2), and
    |cos q2| <= 1, approached next to the unreachable cylinder.

    URDF model: GRAVITY_SAFETY max over the in-box samples of ``gravity_samples`` of
    |G0_j + m G1_j| + 1e-6, per payload m (module docstring).
    """
    if not is_rrp(sc):
        _, G0, G1 = gravity_samples(sc)
        m = np.atleast_1d(np.asarray(payload, dtype=float))
        out = np.empty((m.size, G0.shape[1]))
        for lo in range(0, m.size, 64):
            mm = m[lo:lo + 64, None, None]
            out[lo:lo + 64] = np.max(np.abs(G0[None] + mm * G1[None]), axis=1)
        out = GRAVITY_SAFETY * out + 1e-6
        return out.reshape(np.shape(payload) + (G0.shape[1],))
    dyn = PlantConfig(sc.plant).dynamics
    m3 = dyn.effective_masses[2] + np.asarray(payload, dtype=float)
    kc = sc.controller_params.kc
    mg = m3 * dyn.gravity
    b_max = float(np.sqrt(max(kc[1] ** 2 + kc[2] ** 2 - dyn.l1 ** 2, 0.0)))
    return np.stack([0.0 * mg, mg * b_max, mg], axis=-1)


def disturbance_bound(sc: Scenario, payload, fraction: float = FEASIBLE_FRACTION) -> np.ndarray:
    """Largest |d_j| the promise covers: fraction L_j - max |G_j|, (N, n), floored at 0."""
    lim = sc.controller_params.effort_limit
    return np.maximum(fraction * lim - gravity_bound(sc, payload), 0.0)


def with_limits(sc: Scenario, limit: float | None, noise: tuple[float, float],
                duration: float | None = None, seed: int = 0) -> Scenario:
    """The scenario with effort limits on both sides (controller and plant) and noise.

    ``limit`` None keeps the scenario's limits (a URDF's own); per-joint arrays are sized by
    the model's joint count.
    """
    ctrl, plant = dict(sc.controller), dict(sc.plant)
    n = PlantConfig(sc.plant).n
    if limit is not None:
        ctrl['effort_limit'] = [float(limit)] * n
        plant['effort_limit'] = [float(limit)] * n
    plant.update(noise_position_std=float(noise[0]), noise_velocity_std=float(noise[1]),
                 noise_seed=int(seed), disturbance=[0.0] * n)
    return Scenario(sc.name, sc.path, float(duration or sc.duration), ctrl, plant, sc.reference)


def draw_feasible(sc: Scenario, n: int, seed: int = 0, max_payload: float = 1.0) -> dict:
    """n runs from the feasible set: initial states, payloads and disturbances."""
    rng = np.random.default_rng(seed + 7919)
    q0, payload, x0 = sample_initial_states(sc, n, seed, fill=0.9, max_payload=max_payload)
    bound = disturbance_bound(sc, payload)
    d = bound * rng.uniform(-1.0, 1.0, bound.shape)
    step = rng.uniform(size=n) < 0.5
    # step times as for a run of at least 1 s (they are drawn in [0.5, 0.6 T] s): a shorter
    # run may end before its step, but is not refused (numpy raises for 0.6 T < 0.5 s)
    T = max(sc.duration, 1.0)
    t_on = np.where(step, rng.uniform(0.5, 0.6 * T, n), 0.0)
    goes_off = step & (rng.uniform(size=n) < 0.5)
    t_off = np.where(goes_off, t_on + rng.uniform(0.1 * T, 0.4 * T, n), np.inf)
    return {'q0': q0, 'x0': x0, 'payload': payload, 'd': d, 't_on': t_on, 't_off': t_off,
            'kind': np.where(step, 'step', 'constant'), 'bound': bound}


def step_disturbance(d, t_on, t_off):
    """The per-run disturbance of the draws as ``simulate_batch`` takes it: a callable
    t -> (N, joints), d (N, joints) while t_on <= t < t_off (t_on, t_off (N,))."""
    def at(t: float) -> np.ndarray:
        return d * ((t >= t_on) & (t < t_off))[:, None]
    return at


def sweep_joint(sc: Scenario) -> int:
    """The joint the sweep loads: 2 (the prismatic q3) for the RRP arm, else the joint with
    the largest max |G_j| / L_j without payload."""
    if is_rrp(sc):
        return 2
    lim = sc.controller_params.effort_limit
    return int(np.argmax(gravity_bound(sc, np.zeros(1))[0] / lim))


SWEEP_ONSET = 1.0          # [s] the sweep's disturbance starts here


def draw_sweep(sc: Scenario, levels, runs_per_level: int, seed: int = 1) -> dict:
    """The sweep's draws: constant d_j from t = 1 s at load ratios (|d_j| + max |G_j|) / L_j
    = levels, ``runs_per_level`` runs each, on the joint of ``sweep_joint``: outward d_3 for
    the RRP arm, along gravity at the start for a URDF model."""
    levels = np.asarray(levels, dtype=float)
    n = levels.size * runs_per_level
    q0, payload, x0 = sample_initial_states(sc, n, seed, fill=0.9, max_payload=1.0)
    lim = sc.controller_params.effort_limit
    level = np.repeat(levels, runs_per_level)
    j = sweep_joint(sc)
    d = np.zeros(q0.shape)
    d[:, j] = np.maximum(level * lim[j] - gravity_bound(sc, payload)[:, j], 0.0)
    if not is_rrp(sc):
        # along gravity at the start: the joint then holds |G_j| + |d_j|
        g = PlantConfig(sc.plant).make_dynamics(0.0, payload).gravity(q0)[:, j]
        d[:, j] *= np.where(g > 0.0, -1.0, 1.0)
    draws = {'q0': q0, 'x0': x0, 'payload': payload, 'd': d, 't_on': np.full(n, SWEEP_ONSET),
             't_off': np.full(n, np.inf), 'kind': np.full(n, 'sweep'), 'level': level,
             'bound': disturbance_bound(sc, payload)}
    return draws
