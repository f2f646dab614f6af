"""The box under actuator limits: a batched Monte Carlo study of the feasibility promise.

``safety SCENARIO --runs N --out DIR`` draws N runs from the feasible set and simulates them
together (vectorised, as ``montecarlo``), then sweeps a disturbance beyond the bound:

- initial positions uniform inside 0.9 kc about box_center (reachable, at rest; for a URDF
  model by IK, see ``draws``), payloads U(0, 1) kg;
- per run a constant disturbance (from t = 0) or a step (on, and maybe off again), each joint
  d_j = u_j bound_j with u_j ~ U(-1, 1) and bound_j = 0.8 L_j - max over the box |G_j|
  (the feasibility condition, with the run's payload);
- Gaussian measurement noise on q and dq; optionally lost states and a state delay.

The sweep puts a constant disturbance on one joint from t = 1 s with a load ratio
(|d_j| + max |G_j|) / L_j from below the promise (0.8) to beyond the static limit (1): for the
RRP arm outward on the prismatic joint 3; for a URDF model on the joint with the largest
max |G_j| / L_j (joint 2 of the Panda), along gravity at the run's start (the sign of -G_j).

max over the box |G_j| is closed-form for the RRP arm and sampled for a URDF model (the draws
and the bound are in ``ibnlf_ros.offline.draws``); the runs go through ``driver`` in chunks of
``--batch`` (``driver.SAFETY``). ``--compiled`` runs the chunks on the compiled C engine
(``ibnlf_ros.offline.engine``; RRP arm, no lost states or delays), as ``study --compiled``:
the same draws, noise and disturbances, held to the numpy path to 1e-9
(test_safety_study.py).

Writes DIR/runs.csv (one row per run, the sweep's rows with ``set = sweep``), DIR/summary.json
and DIR/figure.png. Exits 4 when a run inside the feasible set left the box.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from ibnlf_ros.core.errors import ScenarioError
from ibnlf_ros.scenario import Scenario, load_scenario
from sim_plant.config import PlantConfig

from . import driver
from .draws import (
    DEFAULT_LIMIT,
    FEASIBLE_FRACTION,
    GRAVITY_SAFETY,
    GRAVITY_SAMPLES,
    SWEEP_ONSET,
    disturbance_bound,
    draw_feasible,
    draw_sweep,
    gravity_bound,
    gravity_samples,
    is_rrp,
    sweep_joint,
    with_limits,
)
from .progress import ChunkBar
from .simulate import EXIT_LEFT_THE_BOX
from .summary import concatenate, figures

# the draws and the bound are draws' (named here too, as before they moved)
__all__ = ['FEASIBLE_FRACTION', 'GRAVITY_SAMPLES', 'GRAVITY_SAFETY', 'DEFAULT_LIMIT',
           'is_rrp', 'gravity_bound', 'gravity_samples', 'disturbance_bound', 'with_limits',
           'sweep_joint', 'draw_feasible', 'run_study', 'run_sweep', 'main']


def _chunked(sc, draws, batch, label, progress, **faults) -> dict:
    """The drawn runs in chunks of ``batch`` (``driver.SAFETY`` with the faults): their
    summaries as one, and the figure the tables read (rms_z_late)."""
    settings = dataclasses.replace(driver.SAFETY, chunk=batch, **faults)
    logs = driver.run_chunks(sc, draws, settings, label, progress)
    out = concatenate([log['summary'] for log in logs])
    out['rms_z_late'] = figures(out, PlantConfig(sc.plant).dt)['rms_z_late']
    return out


def run_study(sc: Scenario, n: int, seed: int = 0, batch: int = 250, progress=None,
              **faults) -> tuple[dict, dict]:
    """(draws, per-run results) for n runs drawn from the feasible set."""
    draws = draw_feasible(sc, n, seed)
    return draws, _chunked(sc, draws, batch, 'feasible set', progress, **faults)


def run_sweep(sc: Scenario, levels, runs_per_level: int, seed: int = 1, batch: int = 250,
              progress=None, **faults) -> tuple[dict, dict]:
    """Constant d_j from t = 1 s at load ratios (|d_j| + max |G_j|) / L_j = levels, on the
    joint of ``sweep_joint``: outward d_3 for the RRP arm, along gravity for a URDF model
    (``draws.draw_sweep``)."""
    draws = draw_sweep(sc, levels, runs_per_level, seed)
    return draws, _chunked(sc, draws, batch, 'sweep', progress, **faults)


def _load_ratio(sc, draws) -> np.ndarray:
    """max_j (|d_j| + max |G_j|) / L_j per run: <= 0.8 is inside the promise."""
    lim = sc.controller_params.effort_limit
    return np.max((np.abs(draws['d']) + gravity_bound(sc, draws['payload'])) / lim, axis=1)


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
    driver.write_csv(out / 'runs.csv',
                     ['set', 'run', 'kind', 'x0_1', 'x0_2', 'x0_3', 'payload',
                      *[f'd_{j + 1}' for j in range(nj)], 't_on', 't_off', 'load_ratio',
                      'violations', 'max_abs_x_over_kc', 'peak_shortfall',
                      *[f'peak_tau_{j + 1}' for j in range(nj)], 'rms_z_late',
                      'max_weight_norm'], rows)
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
    driver.write_json(out / 'summary.json', summary)
    _figure(out / 'figure.png', sc, study, sweep, summary)
    return summary


def _figure(path: Path, sc, study, sweep, summary) -> None:
    plt = driver.pyplot()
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
    driver.save_figure(fig, path, dpi=110)


def _compiled_refusal(sc: Scenario, a) -> str | None:
    """Why ``--compiled`` cannot run this study (the engine's own reasons, and the faults it
    does not simulate), or None."""
    from .engine.batch import unsupported
    why = unsupported(sc)
    if why is None and (a.drop_every or a.delay_steps):
        why = (f'the compiled engine has no lost states or delays, got --drop-every '
               f'{a.drop_every} --delay-steps {a.delay_steps}')
    return why


def main(argv=None) -> int:
    ap = driver.parser('safety', __doc__)
    ap.add_argument('--runs', type=int, default=200, help='runs in the feasible set (200)')
    ap.add_argument('--out', type=Path, required=True, help='output directory')
    driver.add_limit_argument(ap, ', e.g. 87/12 N m on the Panda')
    ap.add_argument('--duration', type=float, default=10.0, help='run length [s] (default 10)')
    ap.add_argument('--seed', type=int, default=0)
    driver.add_noise_argument(ap)
    ap.add_argument('--drop-every', type=int, default=0, help='lose every n-th state (0: off)')
    ap.add_argument('--delay-steps', type=int, default=0, help='state delay in samples')
    ap.add_argument('--sweep-runs', type=int, default=24, help='runs per sweep level (24)')
    ap.add_argument('--sweep-duration', type=float, default=6.0, help='sweep run length [s]')
    ap.add_argument('--no-sweep', action='store_true', help='skip the sweep beyond the bound')
    ap.add_argument('--batch', type=int, default=250, help='runs simulated together (250)')
    ap.add_argument('--compiled', action='store_true',
                    help='simulate on the compiled C engine (RRP arm; agrees with the numpy '
                         'path to about 1e-9; no --drop-every or --delay-steps)')
    a = ap.parse_args(argv)
    for name in ('runs', 'batch') + (() if a.no_sweep else ('sweep_runs',)):
        if getattr(a, name) < 1:
            print(f'safety: --{name.replace("_", "-")} must be >= 1, got {getattr(a, name)}',
                  file=sys.stderr)
            return 2
    if not ((a.limit is None or a.limit > 0.0) and a.duration > 0.0 and a.sweep_duration > 0.0):
        print(f'safety: --limit, --duration and --sweep-duration must be > 0, got '
              f'{a.limit}, {a.duration}, {a.sweep_duration}', file=sys.stderr)
        return 2
    if not a.no_sweep and a.sweep_duration <= SWEEP_ONSET:
        print(f'safety: --sweep-duration must be > {SWEEP_ONSET:g} s, the time the sweep\'s '
              f'disturbance starts, got {a.sweep_duration:g} (or --no-sweep)', file=sys.stderr)
        return 2
    if a.drop_every < 0 or a.delay_steps < 0 or min(a.noise) < 0.0:
        print('safety: --drop-every, --delay-steps and --noise must be >= 0', file=sys.stderr)
        return 2
    try:
        base = load_scenario(a.scenario)
        a.limit = driver.default_limit(a.limit, base)
        sc = with_limits(base, a.limit, tuple(a.noise), a.duration, a.seed)
        _ = sc.controller_params        # refuse bad limits before simulating
        why = _compiled_refusal(sc, a) if a.compiled else None
    except (ScenarioError, ValueError) as exc:
        print(f'safety: {exc}', file=sys.stderr)
        return 2
    if why is not None:                 # refused here, not by the first chunk
        print(f'safety: --compiled: {why} (scenario {base.name}): run without --compiled',
              file=sys.stderr)
        return 2
    faults = {'drop_every': a.drop_every, 'delay_steps': a.delay_steps,
              'compiled': a.compiled}
    bar = ChunkBar(sys.stderr)
    t0 = time.perf_counter()
    print(f'safety: {a.runs} runs of {sc.name} in the feasible set, {a.duration:g} s each, '
          f'effort_limit {sc.controller_params.effort_limit.tolist()}', file=sys.stderr)
    bar.total = sc.duration
    study = run_study(sc, a.runs, a.seed, a.batch, bar, **faults)
    steps = driver.robot_steps(sc, a.runs)
    sweep = (None, None)
    if not a.no_sweep:
        ssc = with_limits(base, a.limit, tuple(a.noise), a.sweep_duration, a.seed + 1)
        levels = np.round(np.arange(0.6, 1.21, 0.05), 2)
        bar.total = ssc.duration
        sweep = run_sweep(ssc, levels, a.sweep_runs, a.seed + 1, a.batch, bar, **faults)
        steps += driver.robot_steps(ssc, levels.size * a.sweep_runs)
    wall = time.perf_counter() - t0
    meta = {'runs': a.runs, 'duration': sc.duration, 'seed': a.seed, 'noise': a.noise,
            'drop_every': a.drop_every, 'delay_steps': a.delay_steps,
            'engine': 'c' if a.compiled else 'numpy', 'wall_time': wall,
            'robot_steps_per_second': steps / wall,
            'command': driver.command_line('safety', argv)}
    summary = write_outputs(a.out, sc, study, sweep, meta)
    f = summary['feasible']
    print(json.dumps(summary, indent=2))
    print(f'safety: feasible set: {f["runs_with_violations"]} of {f["runs"]} runs left the box '
          f'(worst max|x|/kc {f["worst_abs_x_over_kc"]:.4f}); wrote {a.out}/runs.csv, '
          f'summary.json, figure.png ({wall:.0f} s wall)', file=sys.stderr)
    return EXIT_LEFT_THE_BOX if f['runs_with_violations'] else 0


if __name__ == '__main__':
    sys.exit(main())
