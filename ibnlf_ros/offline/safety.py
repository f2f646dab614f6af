"""The box under actuator limits: a batched Monte Carlo study of the feasibility promise.

``safety SCENARIO --runs N --out DIR`` draws N runs from the feasible set and simulates them
together (vectorised, as ``montecarlo``), then sweeps a disturbance beyond the bound:

- initial positions uniform inside 0.9 kc about box_center (reachable, at rest; for a URDF
  model by IK, see ``montecarlo``), payloads U(0, 1) kg;
- per run a constant disturbance (from t = 0) or a step (on, and maybe off again), each joint
  d_j = u_j bound_j with u_j ~ U(-1, 1) and bound_j = 0.8 L_j - max over the box |G_j|
  (the feasibility condition, with the run's payload);
- Gaussian measurement noise on q and dq; optionally lost states and a state delay.

The sweep puts a constant disturbance on one joint from t = 1 s with a load ratio
(|d_j| + max |G_j|) / L_j from below the promise (0.8) to beyond the static limit (1): for the
RRP arm outward on the prismatic joint 3; for a URDF model on the joint with the largest
max |G_j| / L_j (joint 2 of the Panda), along gravity at the run's start (the sign of -G_j).

max over the box |G_j| is closed-form for the RRP arm. For a URDF model it is sampled:
``GRAVITY_SAMPLES`` = 4000 configurations uniform within the joint limits whose tip lies in
the box (rejection sampling, a fixed seed), G_j = G0_j + m G1_j linear in the payload m (a
point mass at the tip), the maximum over the samples times ``GRAVITY_SAFETY`` = 1.1 plus
1e-6 N m. A sample's maximum is a lower bound of the true one; on the Panda 4000 samples came
within 4 % of the maximum over 60000 (joints 2-7), hence the factor.

Writes DIR/runs.csv (one row per run, the sweep's rows with ``set = sweep``), DIR/summary.json
and DIR/figure.png. Exits 4 when a run inside the feasible set left the box.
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
from ibnlf_ros.scenario import Scenario, load_scenario
from sim_plant.config import PlantConfig

from .montecarlo import sample_initial_states
from .simulate import EXIT_LEFT_THE_BOX, simulate_batch

__all__ = ['FEASIBLE_FRACTION', 'GRAVITY_SAMPLES', 'GRAVITY_SAFETY', 'DEFAULT_LIMIT',
           'is_rrp', 'gravity_bound', 'gravity_samples', 'disturbance_bound', 'with_limits',
           'sweep_joint', 'draw_feasible', 'run_study', 'run_sweep', 'main']

FEASIBLE_FRACTION = 0.8     # |d_j| + max |G_j| <= 0.8 L_j: 20 % of each limit kept to brake
GRAVITY_SAMPLES = 4000      # in-box configurations the URDF gravity bound is the maximum of
GRAVITY_SAFETY = 1.1        # ... times this (a sampled maximum is a lower bound)
DEFAULT_LIMIT = 100.0       # --limit of the RRP arm; a URDF model keeps its own limits


def is_rrp(sc: Scenario) -> bool:
    """True for the hand-written RRP arm on both sides (controller and plant)."""
    return sc.controller.get('robot', 'rrp') == 'rrp' and sc.plant.get('model', 'rrp') == 'rrp'


_GRAVITY: dict = {}


def gravity_samples(sc: Scenario, samples: int = GRAVITY_SAMPLES, seed: int = 20260113):
    """(q (S, n), G0 (S, n), G1 (S, n)) of a URDF plant: S configurations uniform within the
    joint limits with the tip inside the box, gravity G0 without payload and G1 per kg of
    payload at the tip (G = G0 + m G1). Cached per plant, box and sample count."""
    p = sc.controller_params
    key = json.dumps([sc.plant, p.kc.tolist(), p.box_center.tolist(), samples, seed],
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
    _GRAVITY.clear()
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
    T = sc.duration
    t_on = np.where(step, rng.uniform(0.5, 0.6 * T, n), 0.0)
    goes_off = step & (rng.uniform(size=n) < 0.5)
    t_off = np.where(goes_off, t_on + rng.uniform(0.1 * T, 0.4 * T, n), np.inf)
    return {'q0': q0, 'x0': x0, 'payload': payload, 'd': d, 't_on': t_on, 't_off': t_off,
            'kind': np.where(step, 'step', 'constant'), 'bound': bound}


def _disturbance(d, t_on, t_off):
    def at(t: float) -> np.ndarray:
        return d * ((t >= t_on) & (t < t_off))[:, None]
    return at


def _chunked(sc, draws, batch, label, progress, **faults) -> dict:
    """simulate_batch over chunks of ``batch`` runs; concatenated per-run summaries."""
    n = len(draws['payload'])
    parts = []
    for lo in range(0, n, batch):
        sl = slice(lo, min(lo + batch, n))
        cb = progress(f'{label} runs {lo + 1}-{sl.stop} of {n}') if progress else None
        log = simulate_batch(sc, draws['q0'][sl], np.zeros_like(draws['q0'][sl]),
                             draws['payload'][sl], progress=cb, record=False,
                             disturbance=_disturbance(draws['d'][sl], draws['t_on'][sl],
                                                      draws['t_off'][sl]),
                             freeze_diverged=True, **faults)
        parts.append(log['summary'])
    out = {}
    for key in parts[0]:
        if key == 'late_samples':
            out[key] = parts[0][key]
        else:
            out[key] = np.concatenate([p[key] for p in parts])
    out['rms_z_late'] = np.sqrt(np.sum(out['sum_sq_z_late'], axis=1)
                                / max(out['late_samples'], 1))
    return out


def run_study(sc: Scenario, n: int, seed: int = 0, batch: int = 250, progress=None,
              **faults) -> tuple[dict, dict]:
    """(draws, per-run results) for n runs drawn from the feasible set."""
    draws = draw_feasible(sc, n, seed)
    return draws, _chunked(sc, draws, batch, 'feasible set', progress, **faults)


def sweep_joint(sc: Scenario) -> int:
    """The joint the sweep loads: 2 (the prismatic q3) for the RRP arm, else the joint with
    the largest max |G_j| / L_j without payload."""
    if is_rrp(sc):
        return 2
    lim = sc.controller_params.effort_limit
    return int(np.argmax(gravity_bound(sc, np.zeros(1))[0] / lim))


def run_sweep(sc: Scenario, levels, runs_per_level: int, seed: int = 1, batch: int = 250,
              progress=None, **faults) -> tuple[dict, dict]:
    """Constant d_j from t = 1 s at load ratios (|d_j| + max |G_j|) / L_j = levels, on the
    joint of ``sweep_joint``: outward d_3 for the RRP arm, along gravity for a URDF model."""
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
    draws = {'q0': q0, 'x0': x0, 'payload': payload, 'd': d, 't_on': np.full(n, 1.0),
             't_off': np.full(n, np.inf), 'kind': np.full(n, 'sweep'), 'level': level,
             'bound': disturbance_bound(sc, payload)}
    return draws, _chunked(sc, draws, batch, 'sweep', progress, **faults)


def _load_ratio(sc, draws) -> np.ndarray:
    """max_j (|d_j| + max |G_j|) / L_j per run: <= 0.8 is inside the promise."""
    lim = sc.controller_params.effort_limit
    return np.max((np.abs(draws['d']) + gravity_bound(sc, draws['payload'])) / lim, axis=1)


def _bar(stream):
    """A progress printer per chunk: a bar over sim time, refreshed about once a second."""
    def for_chunk(label: str):
        last = [0.0]

        def cb(t: float, total=None) -> None:
            now = time.monotonic()
            if now - last[0] < 1.0 and t < _bar.total:
                return
            last[0] = now
            frac = min(t / _bar.total, 1.0)
            filled = int(30 * frac)
            stream.write(f'\r  {label}: [{"#" * filled}{"." * (30 - filled)}] '
                         f'{100 * frac:5.1f} %')
            if frac >= 1.0:
                stream.write('\n')
            stream.flush()
        return cb
    return for_chunk


_bar.total = 1.0


def write_outputs(out: Path, sc: Scenario, study, sweep, meta: dict) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for name, (draws, res) in (('feasible', study), ('sweep', sweep)):
        if draws is None:
            continue
        ratio = _load_ratio(sc, draws)
        for i in range(len(draws['payload'])):
            rows.append([name, i, draws['kind'][i], *np.round(draws['x0'][i], 6).tolist(),
                         round(float(draws['payload'][i]), 6),
                         *np.round(draws['d'][i], 4).tolist(), float(draws['t_on'][i]),
                         float(draws['t_off'][i]), round(float(ratio[i]), 6),
                         int(res['violations'][i]),
                         round(float(np.max(res['max_abs_x_over_kc'][i])), 6),
                         round(float(np.max(res['peak_shortfall'][i])), 4),
                         *np.round(res['peak_tau'][i], 3).tolist(),
                         round(float(res['rms_z_late'][i]), 6),
                         round(float(np.max(res['max_weight_norms'][i])), 4)])
    nj = study[0]['d'].shape[1]
    with open(out / 'runs.csv', 'w', newline='') as fh:
        w = csv.writer(fh)
        w.writerow(['set', 'run', 'kind', 'x0_1', 'x0_2', 'x0_3', 'payload',
                    *[f'd_{j + 1}' for j in range(nj)], 't_on', 't_off', 'load_ratio',
                    'violations', 'max_abs_x_over_kc', 'peak_shortfall',
                    *[f'peak_tau_{j + 1}' for j in range(nj)], 'rms_z_late',
                    'max_weight_norm'])
        w.writerows(rows)
    draws, res = study
    viol = res['violations']
    summary = dict(meta, **{
        'scenario': sc.name, 'effort_limit': sc.controller_params.effort_limit.tolist(),
        'feasible_fraction': FEASIBLE_FRACTION,
        'gravity_bound_payload_0': gravity_bound(sc, np.zeros(1))[0].tolist(),
        'gravity_bound_payload_1': gravity_bound(sc, np.ones(1))[0].tolist(),
        'gravity_bound_method': ('closed form' if is_rrp(sc) else
                                 f'max over {GRAVITY_SAMPLES} in-box samples x '
                                 f'{GRAVITY_SAFETY:g} + 1e-6'),
        'feasible': {
            'runs': int(viol.size),
            'runs_with_violations': int(np.count_nonzero((viol > 0) | res['diverged'])),
            'runs_diverged': int(np.count_nonzero(res['diverged'])),
            'total_violations': int(np.sum(viol)),
            'worst_abs_x_over_kc': float(np.max(res['max_abs_x_over_kc'])),
            'max_load_ratio': float(np.max(_load_ratio(sc, draws))),
            'peak_shortfall': float(np.max(res['peak_shortfall'])),
            'median_rms_z_late': float(np.median(res['rms_z_late'])),
            'worst_rms_z_late': float(np.max(res['rms_z_late'])),
            'max_weight_norm': float(np.max(res['max_weight_norms'])),
            'peak_tau': np.max(res['peak_tau'], axis=0).tolist(),
            'kinds': {k: int(np.count_nonzero(draws['kind'] == k)) for k in ('constant', 'step')},
        }})
    if sweep[0] is not None:
        sd, sr = sweep
        table = []
        for lv in np.unique(sd['level']):
            m = sd['level'] == lv
            table.append({'load_ratio': float(lv), 'runs': int(np.count_nonzero(m)),
                          'violation_rate': float(np.mean((sr['violations'][m] > 0)
                                                          | sr['diverged'][m])),
                          'diverged': int(np.count_nonzero(sr['diverged'][m])),
                          'worst_abs_x_over_kc': float(np.max(sr['max_abs_x_over_kc'][m])),
                          'median_peak_shortfall': float(np.median(sr['peak_shortfall'][m]
                                                                   .max(axis=1)))})
        summary['sweep'] = table
        summary['sweep_joint'] = sweep_joint(sc) + 1
    (out / 'summary.json').write_text(json.dumps(summary, indent=2) + '\n')
    _figure(out / 'figure.png', sc, study, sweep, summary)
    return summary


def _figure(path: Path, sc, study, sweep, summary) -> None:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.6))
    draws, res = study
    ax = axes[0]
    worst = np.max(res['max_abs_x_over_kc'], axis=1)
    ratio = _load_ratio(sc, draws)
    for kind, mk in (('constant', 'o'), ('step', '^')):
        m = draws['kind'] == kind
        ax.scatter(ratio[m], worst[m], s=9, marker=mk, alpha=0.6, label=f'{kind} disturbance')
    ax.axhline(1.0, color='r', lw=1, label='the bound |x_i - c_i| = kc_i')
    ax.axvline(FEASIBLE_FRACTION, color='k', ls='--', lw=1, label='feasibility bound 0.8')
    f = summary['feasible']
    ax.set_title(f'(a) feasible set: {f["runs"]} runs, {f["runs_with_violations"]} left the box')
    ax.set_xlabel('load ratio max_j (|d_j| + max|G_j|) / L_j')
    ax.set_ylabel('max_i max_t |x_i - c_i| / kc_i')
    ax.set_ylim(0.0, 1.1)
    ax.legend(loc='lower left', fontsize=8)
    ax = axes[1]
    if sweep[0] is not None:
        tab = summary['sweep']
        j = summary['sweep_joint']
        push = 'outward' if is_rrp(sc) else 'along gravity'
        lv = [r['load_ratio'] for r in tab]
        ax.plot(lv, [r['violation_rate'] for r in tab], 'o-', label='runs that left the box')
        ax.axvspan(0.0, FEASIBLE_FRACTION, color='g', alpha=0.08, label='promised: 0 violations')
        ax.axvline(FEASIBLE_FRACTION, color='k', ls='--', lw=1)
        ax.axvline(1.0, color='r', lw=1, label=f'static limit |d_{j}| + max|G_{j}| = L_{j}')
        ax.set_xlim(min(lv) - 0.05, max(lv) + 0.05)
        ax.set_ylim(-0.03, 1.03)
        ax.set_xlabel(f'load ratio (|d_{j}| + max|G_{j}|) / L_{j}, {push} d_{j} from t = 1 s')
        ax.set_ylabel('violation rate')
        ax.set_title(f'(b) beyond the bound: {tab[0]["runs"]} runs per level')
        ax.legend(loc='upper left', fontsize=8)
    else:
        ax.axis('off')
        ax.text(0.5, 0.5, '(b) the sweep beyond the bound was skipped (--no-sweep)',
                ha='center', va='center', transform=ax.transAxes)
    fig.suptitle(f'{sc.name} with effort_limit {summary["effort_limit"]}, '
                 f'{summary["duration"]:g} s runs')
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog='safety', description=__doc__.split('\n\n')[0])
    ap.add_argument('scenario', help='paper, tuned, or a path to a scenario YAML')
    ap.add_argument('--runs', type=int, default=200, help='runs in the feasible set (200)')
    ap.add_argument('--out', type=Path, required=True, help='output directory')
    ap.add_argument('--limit', type=float, default=None,
                    help='effort limit on every joint, controller and plant (default 100 for '
                         'the RRP arm; a URDF model keeps its own, e.g. 87/12 N m on the Panda)')
    ap.add_argument('--duration', type=float, default=10.0, help='run length [s] (default 10)')
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--noise', type=float, nargs=2, default=[1e-4, 1e-3],
                    metavar=('Q_STD', 'DQ_STD'), help='measurement noise (1e-4 1e-3)')
    ap.add_argument('--drop-every', type=int, default=0, help='lose every n-th state (0: off)')
    ap.add_argument('--delay-steps', type=int, default=0, help='state delay in samples')
    ap.add_argument('--sweep-runs', type=int, default=24, help='runs per sweep level (24)')
    ap.add_argument('--sweep-duration', type=float, default=6.0, help='sweep run length [s]')
    ap.add_argument('--no-sweep', action='store_true', help='skip the sweep beyond the bound')
    ap.add_argument('--batch', type=int, default=250, help='runs simulated together (250)')
    a = ap.parse_args(argv)
    for name in ('runs', 'batch'):
        if getattr(a, name) < 1:
            print(f'safety: --{name} must be >= 1, got {getattr(a, name)}', file=sys.stderr)
            return 2
    if not ((a.limit is None or a.limit > 0.0) and a.duration > 0.0 and a.sweep_duration > 0.0):
        print(f'safety: --limit, --duration and --sweep-duration must be > 0, got '
              f'{a.limit}, {a.duration}, {a.sweep_duration}', file=sys.stderr)
        return 2
    if a.drop_every < 0 or a.delay_steps < 0 or min(a.noise) < 0.0:
        print('safety: --drop-every, --delay-steps and --noise must be >= 0', file=sys.stderr)
        return 2
    try:
        base = load_scenario(a.scenario)
        if a.limit is None and is_rrp(base):
            a.limit = DEFAULT_LIMIT
        sc = with_limits(base, a.limit, tuple(a.noise), a.duration, a.seed)
        _ = sc.controller_params        # refuse bad limits before simulating
    except (ScenarioError, ValueError) as exc:
        print(f'safety: {exc}', file=sys.stderr)
        return 2
    faults = {'drop_every': a.drop_every, 'delay_steps': a.delay_steps}
    bar = _bar(sys.stderr)
    t0 = time.perf_counter()
    print(f'safety: {a.runs} runs of {sc.name} in the feasible set, {a.duration:g} s each, '
          f'effort_limit {sc.controller_params.effort_limit.tolist()}', file=sys.stderr)
    _bar.total = sc.duration
    study = run_study(sc, a.runs, a.seed, a.batch, bar, **faults)
    steps = a.runs * (round(sc.duration / PlantConfig(sc.plant).dt) + 1)
    sweep = (None, None)
    if not a.no_sweep:
        ssc = with_limits(base, a.limit, tuple(a.noise), a.sweep_duration, a.seed + 1)
        levels = np.round(np.arange(0.6, 1.21, 0.05), 2)
        _bar.total = ssc.duration
        sweep = run_sweep(ssc, levels, a.sweep_runs, a.seed + 1, a.batch, bar, **faults)
        steps += levels.size * a.sweep_runs * (round(ssc.duration / PlantConfig(ssc.plant).dt)
                                               + 1)
    wall = time.perf_counter() - t0
    meta = {'runs': a.runs, 'duration': sc.duration, 'seed': a.seed, 'noise': a.noise,
            'drop_every': a.drop_every, 'delay_steps': a.delay_steps, 'wall_time': wall,
            'robot_steps_per_second': steps / wall,
            'command': 'safety ' + ' '.join(sys.argv[1:] if argv is None else argv)}
    summary = write_outputs(a.out, sc, study, sweep, meta)
    f = summary['feasible']
    print(json.dumps(summary, indent=2))
    print(f'safety: feasible set: {f["runs_with_violations"]} of {f["runs"]} runs left the box '
          f'(worst max|x|/kc {f["worst_abs_x_over_kc"]:.4f}); wrote {a.out}/runs.csv, '
          f'summary.json, figure.png ({wall:.0f} s wall)', file=sys.stderr)
    return EXIT_LEFT_THE_BOX if f['runs_with_violations'] else 0


if __name__ == '__main__':
    sys.exit(main())
