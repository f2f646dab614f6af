"""Batched Monte Carlo: N closed loops of one scenario simulated together, vectorised.

Each run draws a reachable initial position inside the constraint box and a payload; the
controller and the plant step all N at once. ``montecarlo SCENARIO --runs N --out DIR``
writes DIR/runs.csv (one row per run) and DIR/summary.json.

Initial states, at rest: for the RRP arm x uniform in fill kc and q by its inverse kinematics
(unchanged draws); for a URDF model x uniform in box_center + fill kc and q by a damped
least-squares IK from the scenario's initial configuration perturbed by U(-0.3, 0.3) rad per
joint, kept when it converged, lies inside the joint limits (``kin.position_limits``, 0.05 rad
clear of each) and is well conditioned (smallest singular value of the 3 x n position
Jacobian >= ``SIGMA_MIN`` = 0.05 m/rad; the controller damps its null space below 0.03).
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path

import numpy as np

from ibnlf_ros.core.errors import ScenarioError
from ibnlf_ros.core.kinematics import RRPKinematics
from ibnlf_ros.scenario import Scenario, load_scenario
from sim_plant.config import PlantConfig

from .simulate import _progress_printer, simulate_batch

__all__ = ['sample_initial_states', 'sample_urdf_configurations', 'SIGMA_MIN', 'run_montecarlo',
           'main']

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


def run_montecarlo(sc: Scenario, n: int, seed: int = 0, max_payload: float = 0.5,
                   progress=None) -> dict:
    q0, payloads, x0 = sample_initial_states(sc, n, seed, max_payload=max_payload)
    log = simulate_batch(sc, q0, np.zeros_like(q0), payloads, progress=progress)
    kc = log['kc']
    t = log['t']
    late = t >= t[-1] - 4.0
    z = log['z']
    ratio = np.abs(log['x'] - log['box_center']) / kc
    return {
        'x0': x0, 'payload': payloads,
        'violations': np.count_nonzero(np.any(ratio >= 1.0, axis=2), axis=0),
        'max_abs_x_over_kc': np.max(ratio, axis=(0, 2)),
        'rms_z_late': np.sqrt(np.mean(np.sum(z[late] ** 2, axis=2), axis=0)),
        'peak_tau': np.max(np.abs(log['tau']), axis=(0, 2)),
        'log': log,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog='montecarlo', description=__doc__.split('\n\n')[0])
    ap.add_argument('scenario', help='paper, tuned, or a path to a scenario YAML')
    ap.add_argument('--runs', type=int, default=64, help='number of runs N (default 64)')
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--max-payload', type=float, default=0.5, help='payload ~ U(0, this) [kg]')
    ap.add_argument('--duration', type=float, default=None)
    ap.add_argument('--out', type=Path, required=True)
    a = ap.parse_args(argv)
    if a.runs < 1:
        print(f'montecarlo: --runs must be >= 1, got {a.runs}', file=sys.stderr)
        return 2
    try:
        sc = load_scenario(a.scenario, a.duration)
    except ScenarioError as exc:
        print(f'montecarlo: {exc}', file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    r = run_montecarlo(sc, a.runs, a.seed, a.max_payload,
                       progress=_progress_printer(sys.stderr, sc.duration))
    wall = time.perf_counter() - t0
    a.out.mkdir(parents=True, exist_ok=True)
    with open(a.out / 'runs.csv', 'w', newline='') as fh:
        w = csv.writer(fh)
        w.writerow(['run', 'x0_1', 'x0_2', 'x0_3', 'payload', 'violations',
                    'max_abs_x_over_kc', 'rms_z_late', 'peak_tau'])
        for i in range(a.runs):
            w.writerow([i, *r['x0'][i].tolist(), r['payload'][i], int(r['violations'][i]),
                        r['max_abs_x_over_kc'][i], r['rms_z_late'][i], r['peak_tau'][i]])
    steps = len(r['log']['t']) * a.runs
    summary = {'scenario': sc.name, 'runs': a.runs, 'seed': a.seed, 'duration': sc.duration,
               'total_violations': int(np.sum(r['violations'])),
               'worst_abs_x_over_kc': float(np.max(r['max_abs_x_over_kc'])),
               'median_rms_z_late': float(np.median(r['rms_z_late'])),
               'worst_rms_z_late': float(np.max(r['rms_z_late'])),
               'wall_time': wall, 'robot_steps_per_second': steps / wall}
    (a.out / 'summary.json').write_text(json.dumps(summary, indent=2) + '\n')
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == '__main__':
    sys.exit(main())
