"""Batched Monte Carlo: N closed loops of one scenario simulated together, vectorised.

Each run draws a reachable initial position inside the constraint box and a payload
(``draws.sample_initial_states``); the controller and the plant step all N at once, under the
scenario's own disturbance and noise (``driver.MONTECARLO``: one chunk, every series
recorded). ``montecarlo SCENARIO --runs N --out DIR`` writes DIR/runs.csv (one row per run)
and DIR/summary.json.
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

from .draws import SIGMA_MIN, sample_initial_states, sample_urdf_configurations
from .driver import MONTECARLO, parser, simulate_chunk, write_csv, write_json
from .progress import sim_time_printer
from .summary import figures

# the draws are draws' (named here too, as before they moved)
__all__ = ['sample_initial_states', 'sample_urdf_configurations', 'SIGMA_MIN', 'run_montecarlo',
           'main']


def run_montecarlo(sc: Scenario, n: int, seed: int = 0, max_payload: float = 0.5,
                   progress=None, compiled: bool = False) -> dict:
    """n runs from initial states and payloads U(0, max_payload) of ``seed``: per-run
    violations, max |x|/kc, late RMS |z| and peak |tau|, and the recorded ``log``.
    ``compiled``: on the C engine (the iBLF on the RRP arm; equal to numpy to 1e-9).

    violations and max |x|/kc are of the measured position (the logged x, as ``simulate``
    reports a run); the summary's, which the other studies read, are of the true one.
    """
    q0, payloads, x0 = sample_initial_states(sc, n, seed, max_payload=max_payload)
    settings = dataclasses.replace(MONTECARLO, compiled=True) if compiled else MONTECARLO
    log = simulate_chunk(sc, {'q0': q0, 'payload': payloads}, settings, progress=progress)
    fig = figures(log['summary'], PlantConfig(sc.plant).dt)
    ratio = np.abs(log['x'] - log['box_center']) / log['kc']
    return {
        'x0': x0, 'payload': payloads,
        'violations': np.count_nonzero(np.any(ratio >= 1.0, axis=2), axis=0),
        'max_abs_x_over_kc': np.max(ratio, axis=(0, 2)),
        'rms_z_late': fig['rms_z_late'],
        'peak_tau': fig['peak_tau'],
        'log': log,
    }


def main(argv=None) -> int:
    ap = parser('montecarlo', __doc__)
    ap.add_argument('--runs', type=int, default=64, help='number of runs N (default 64)')
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--max-payload', type=float, default=0.5,
                    help='payload ~ U(0, this) [kg] (default 0.5)')
    ap.add_argument('--duration', type=float, default=None)
    ap.add_argument('--out', type=Path, required=True)
    a = ap.parse_args(argv)
    if a.runs < 1:
        print(f'montecarlo: --runs must be >= 1, got {a.runs}', file=sys.stderr)
        return 2
    if not a.max_payload >= 0.0:        # U(0, negative) is numpy's traceback otherwise
        print(f'montecarlo: --max-payload must be >= 0 kg, got {a.max_payload}',
              file=sys.stderr)
        return 2
    try:
        sc = load_scenario(a.scenario, a.duration)
    except ScenarioError as exc:
        print(f'montecarlo: {exc}', file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    r = run_montecarlo(sc, a.runs, a.seed, a.max_payload,
                       progress=sim_time_printer(sys.stderr, sc.duration))
    wall = time.perf_counter() - t0
    a.out.mkdir(parents=True, exist_ok=True)
    write_csv(a.out / 'runs.csv',
              ['run', 'x0_1', 'x0_2', 'x0_3', 'payload', 'violations', 'max_abs_x_over_kc',
               'rms_z_late', 'peak_tau'],
              ([i, *r['x0'][i].tolist(), r['payload'][i], int(r['violations'][i]),
                r['max_abs_x_over_kc'][i], r['rms_z_late'][i], r['peak_tau'][i]]
               for i in range(a.runs)))
    steps = len(r['log']['t']) * a.runs
    summary = {'scenario': sc.name, 'runs': a.runs, 'seed': a.seed, 'duration': sc.duration,
               'total_violations': int(np.sum(r['violations'])),
               'worst_abs_x_over_kc': float(np.max(r['max_abs_x_over_kc'])),
               'median_rms_z_late': float(np.median(r['rms_z_late'])),
               'worst_rms_z_late': float(np.max(r['rms_z_late'])),
               'wall_time': wall, 'robot_steps_per_second': steps / wall}
    write_json(a.out / 'summary.json', summary)
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == '__main__':
    sys.exit(main())
