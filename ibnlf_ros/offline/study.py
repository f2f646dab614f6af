"""What the iBLF buys: the same Monte Carlo draws run through every law, one table.

``study SCENARIO --laws iblf,blf,nn,pd,ctc --runs N --out DIR`` draws N runs as the ``safety``
study does (initial states at rest inside 0.9 kc, payloads U(0, 1) kg, constant or step joint
disturbances within the feasibility bound 0.8 L_j - max |G_j|, Gaussian noise on q and dq)
under effort limits (``--limit``, 100 by default as ``safety``), and simulates every law on
exactly those draws and that noise. The runs go in chunks of ``--chunk``; each finished
chunk is saved under DIR/chunks/ and never recomputed when the same command runs again (an
interrupted study resumes; adding a law to ``--laws`` runs only the new law). The noise of a
chunk is seeded by (seed, chunk index), so the result depends on the seed and the chunk size,
never on the order in which chunks run, nor on where: ``--engine dask`` sends each chunk to a
Dask cluster as one task (``--address`` of its scheduler, or a local cluster on 127.0.0.1)
and gets the very same numbers back.

References (``--reference``): ``scenario`` (the file's), ``graze`` (the scenario's sinusoid
stretched until it passes within 3 % of the bound on every axis), ``waypoints`` (a
rest-to-rest tour of the corners of a square at 0.7 kc in the (x2, x3) plane), both about
box_center, or ``suite``: a seeded random smooth reference per run, from the reference suite
of ``references.py`` (run i: a circle, Lissajous curve, three-axis reference or waypoint tour
by i mod 4, each inside 0.9 kc by the exact check; the RRP arm in the paper's box only).

The learning table (``--reference suite``): on the references of the first ``--learning``
runs (8 by default), each model-free law (iblf, blf, nn of ``--laws``) runs with the
scenario's NN and with learning off (the paper's leaky NN, ``references.learning_off``), and
computed torque with the true model (``ctc``) gives the model-based floor; every run starts on
its reference, with effort limits 1000, no payload, disturbance or noise (the conditions of
the learning targets, whatever ``--limit`` and ``--noise``), and reports the late RMS ||z||
(the last 4 s) and its violations. Its columns are cached under DIR/chunks/ as the chunks
are, and it is appended to DIR/table.md and written to summary.json (``learning``).

A URDF scenario (e.g. ``panda``) runs every law on the URDF plant (Pinocchio, a payload per
run), under its own effort limits unless ``--limit`` is given; ``pd`` and ``ctc`` get the
plant's model, payloads included, and the model-free laws see x - box_center. The compiled
engine (``--compiled``) is RRP only and is refused for it.

Writes DIR/table.md, DIR/summary.json, DIR/runs.csv (one row per law and run) and
DIR/figure.png (boxplots of RMS |z| and of the minimum barrier margin, the violation rate per
law, and run 0 of every law overlaid).

The draws are ``draws.draw_feasible``; a chunk runs through ``driver.simulate_chunk`` with
``StudySpec.settings(law)`` and is reduced by ``summary.figures``; this module holds the
spec, the resumable chunk store, the Dask engine and the table.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ibnlf_ros.core.baselines import LAWS, MODEL_FREE_LAWS
from ibnlf_ros.core.errors import ScenarioError
from ibnlf_ros.core.reference import check_inside, make_reference
from ibnlf_ros.scenario import Scenario, load_scenario
from sim_plant.config import PlantConfig

from . import driver, references
from .draws import draw_feasible, is_rrp, with_limits
from .progress import ProgressBar
from .summary import FIGURES, figures

__all__ = ['StudySpec', 'REFERENCES', 'ENGINES', 'study_scenario', 'run_chunk', 'run_study',
           'run_references', 'learning_scenario', 'learning_columns', 'run_learning',
           'learning_rows', 'learning_markdown', 'meets_target', 'summarise', 'write_outputs',
           'cvar', 'main']

REFERENCES = ('scenario', 'graze', 'waypoints', 'suite')
ENGINES = ('local', 'dask')
GRAZE = 0.97             # graze: peak |x_d,i| = GRAZE kc_i
LEARNING_LIMIT = 1000.0  # the learning table's effort limits (the learning targets')
LEARNING_REFS = 8        # references in the learning table by default (2 of each kind)
RUN_KEYS = FIGURES        # the per-run figures of a chunk (summary.figures), saved and tabled


@dataclass(frozen=True)
class StudySpec:
    """Everything that fixes the draws and the runs (the laws excepted)."""
    scenario: str
    runs: int
    seed: int = 0
    chunk: int = 100
    duration: float | None = None
    limit: float | None = 100.0
    noise: tuple[float, float] = (1e-4, 1e-3)
    reference: str = 'scenario'
    compiled: bool = False        # iblf chunks on the compiled engine (agrees to ~1e-9);
    #                               'c' and 'numba' (the removed engine's name) mean True
    learning: int = LEARNING_REFS  # --reference suite: references in the learning table

    def __post_init__(self) -> None:
        for name in ('runs', 'chunk'):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f'{name} must be an integer >= 1, got {v!r}')
        if self.reference not in REFERENCES:
            raise ValueError(f'reference must be one of {list(REFERENCES)}, got '
                             f'{self.reference!r}')
        if self.duration is not None and not self.duration > 0.0:
            raise ValueError(f'duration must be > 0 s, got {self.duration!r}')
        if self.limit is not None and not self.limit > 0.0:
            raise ValueError(f'limit must be > 0, got {self.limit!r}')
        if min(self.noise) < 0.0:
            raise ValueError(f'noise must be >= 0, got {list(self.noise)}')
        if self.compiled not in (False, True, 'numba', 'c'):
            raise ValueError(f"compiled must be False, True, 'numba' or 'c', got "
                             f'{self.compiled!r}')
        object.__setattr__(self, 'compiled', bool(self.compiled))
        if not isinstance(self.learning, int) or self.learning < 0:
            raise ValueError(f'learning must be an integer >= 0 (references in the learning '
                             f'table), got {self.learning!r}')

    @property
    def chunks(self) -> int:
        return math.ceil(self.runs / self.chunk)

    def settings(self, law: str) -> driver.RunSettings:
        """How a chunk of this study runs under ``law`` (``driver.STUDY``, this spec's chunk,
        noise seeded per chunk by the seed, the compiled engine for iblf if asked)."""
        return dataclasses.replace(driver.STUDY, chunk=self.chunk, law=law,
                                   noise_seed=self.seed,
                                   compiled=self.compiled and law == 'iblf')

    def key(self) -> dict:
        d = asdict(self)
        d['noise'] = list(self.noise)
        if self.reference != 'suite':      # the manifests of earlier studies stay valid
            del d['learning']
        return d


def _reference(sc: Scenario, kind: str) -> dict:
    ref = dict(sc.reference)
    kc = sc.controller_params.kc
    center = sc.controller_params.box_center
    if kind == 'graze':
        if ref['type'] != 'sinusoid':
            raise ScenarioError(f'--reference graze stretches a sinusoid; the scenario has '
                                f'{ref["type"]!r}')
        off = np.array(ref['offset'], dtype=float) - center
        amp = np.hypot(ref['sin_amplitude'], ref['cos_amplitude'])
        # the peak |offset - c| + amp goes to GRAZE kc: stretch the amplitude, or move the offset
        scale = np.where(amp > 0, (GRAZE * kc - np.abs(off)) / np.where(amp > 0, amp, 1), 1)
        ref['sin_amplitude'] = (np.array(ref['sin_amplitude']) * scale).tolist()
        ref['cos_amplitude'] = (np.array(ref['cos_amplitude']) * scale).tolist()
        ref['offset'] = (center + np.where(amp > 0, off, np.sign(off + (off == 0)) * GRAZE
                                           * kc)).tolist()
    elif kind == 'waypoints':
        c = 0.7 * kc
        corners = [(center + v).tolist() for v in
                   ([0.0, c[1], c[2]], [0.0, -c[1], c[2]], [0.0, -c[1], -c[2]],
                    [0.0, c[1], -c[2]])]
        n = int(math.ceil(sc.duration / 1.5)) + 2
        pts = [corners[i % 4] for i in range(n)]
        ref = dict(ref, type='waypoints', waypoint_times=[1.5 * i for i in range(n)],
                   waypoints=[v for p in pts for v in p])
    return ref


def study_scenario(spec: StudySpec) -> Scenario:
    """The scenario of the study: limits, noise and reference applied (noise seed per chunk)."""
    base = load_scenario(spec.scenario, spec.duration)
    if spec.compiled and not is_rrp(base):
        raise ScenarioError(f'--compiled: the compiled engine (ibnlf_ros.offline.engine) '
                            f'simulates the RRP arm only; scenario {base.name} has the model '
                            f'{base.plant.get("model", "rrp")!r} (robot '
                            f'{base.controller.get("robot", "rrp")!r}): run without --compiled')
    sc = with_limits(base, spec.limit, spec.noise, spec.duration or base.duration, spec.seed)
    sc = Scenario(sc.name, sc.path, sc.duration, sc.controller, sc.plant,
                  _reference(sc, spec.reference))
    if spec.reference == 'suite':
        why = references.fits_suite(sc)
        if why is None and spec.compiled:
            why = ('--compiled runs one reference for every run; --reference suite runs the '
                   'numpy path: run without --compiled')
        if why is not None:
            raise ScenarioError(f'--reference suite: {why}')
        for name, r in _suite(spec, sc.duration):       # each inside the box, exactly
            try:
                check_inside(make_reference(dict(sc.reference, **r)),
                             sc.controller_params.kc, 0.0, sc.duration)
            except ValueError as exc:
                raise ScenarioError(f'--reference suite: reference {name}: {exc}') from None
        return sc
    if spec.compiled:
        from .engine.batch import unsupported
        why = unsupported(sc)
        if why is not None:     # refused here, not by the first chunk with a traceback
            raise ScenarioError(f'--compiled: {why} (scenario {base.name}): run without '
                                f'--compiled')
    check_inside(sc.make_reference(), sc.controller_params.kc, 0.0, sc.duration,
                 sc.controller_params.box_center)
    return sc


_DRAWS: dict = {}
_SUITES: dict = {}


def _suite(spec: StudySpec, duration: float) -> list:
    """--reference suite: [(name, reference parameters)] of every run (seeded by the seed)."""
    k = (spec.seed, spec.runs, spec.learning, float(duration))
    if k not in _SUITES:
        _SUITES.clear()
        _SUITES[k] = references.for_runs(spec.seed, max(spec.runs, spec.learning), duration)
    return _SUITES[k]


def run_references(spec: StudySpec) -> list:
    """The suite's references of the study's runs, [(name, reference parameters)], run i
    first (``--reference suite`` only)."""
    if spec.reference != 'suite':
        raise ValueError(f"run references exist for --reference suite, got {spec.reference!r}")
    return _suite(spec, study_scenario(spec).duration)[:spec.runs]


def _draws(spec: StudySpec, sc: Scenario) -> dict:
    k = json.dumps(spec.key(), sort_keys=True)
    if k not in _DRAWS:
        _DRAWS.clear()
        # the safety study's draws; step times are drawn as for a run of at least 1 s
        # (draw_feasible needs 0.6 T > 0.5 s), so a shorter run may end before its step
        _DRAWS[k] = draw_feasible(sc.with_duration(max(sc.duration, 1.0)), spec.runs,
                                  spec.seed)
    return _DRAWS[k]


def run_chunk(spec: StudySpec, law: str, index: int, progress=None) -> dict:
    """Simulate runs [index chunk, (index + 1) chunk) under ``law``; per-run metrics (arrays).

    Pure in (spec, law, index): what a worker on another machine computes is the same.
    """
    if law not in LAWS:
        raise ValueError(f'law must be one of {list(LAWS)}, got {law!r}')
    if not 0 <= index < spec.chunks:
        raise ValueError(f'chunk index must be in 0..{spec.chunks - 1}, got {index}')
    sc = study_scenario(spec)
    draws = _draws(spec, sc)
    settings = spec.settings(law)
    sl = settings.runs_of(index, spec.runs)
    if spec.reference == 'suite':                   # this chunk's runs, each its reference
        sc = references.with_references(sc, [r for _, r in _suite(spec, sc.duration)[sl]])
    log = driver.simulate_chunk(sc, draws, settings, index, progress)
    s = log['summary']
    out = figures(s, PlantConfig(sc.plant).dt)
    out.update({
        # wall time of one robot's control step: the batched step over the chunk's runs
        'step_seconds': s['step_seconds'] / (sl.stop - sl.start),
        # runs whose plant state diverged, held there from then on (SimulatedArm)
        'diverged': s.get('diverged', np.zeros(sl.stop - sl.start, dtype=bool)),
    })
    if index == 0:
        out['track_t'] = log['t']
        out['track_x'] = s['track_x']
        out['track_x_ref'] = s['track_x_ref']
    return out


def learning_scenario(spec: StudySpec) -> Scenario:
    """The scenario of the learning table: the file's, at the study's duration, with effort
    limits ``LEARNING_LIMIT`` on both sides and no noise, payload or disturbance."""
    base = load_scenario(spec.scenario, spec.duration)
    return with_limits(base, LEARNING_LIMIT, (0.0, 0.0), spec.duration or base.duration)


def learning_columns(laws) -> list:
    """[(label, law, learning)] of the learning table: every model-free law of ``laws`` with
    the scenario's NN ('on') and with learning off ('off'), then ctc ('model')."""
    cols = []
    for law in laws:
        if law in MODEL_FREE_LAWS:
            cols += [(law, law, 'on'), (f'{law}-off', law, 'off')]
    return cols + [('ctc', 'ctc', 'model')] if cols else []


def run_learning(spec: StudySpec, laws, out: Path, stream=None) -> dict | None:
    """The learning table's runs (``--reference suite``), each column cached as
    DIR/chunks/learning-LABEL.npz: {'references': [(name, parameters)], 'columns': {label:
    {'late_rms', 'violations', 'diverged'} (N,)}, 'computed': columns run now}; None when
    there is nothing to run."""
    cols = learning_columns(laws)
    if spec.reference != 'suite' or spec.learning == 0 or not cols:
        return None
    sc = learning_scenario(spec)
    refs = _suite(spec, sc.duration)[:spec.learning]
    specs = [r for _, r in refs]
    out = Path(out)
    (out / 'chunks').mkdir(parents=True, exist_ok=True)
    done, computed = {}, 0
    for label, law, kind in cols:
        path = out / 'chunks' / f'learning-{label}.npz'
        if not path.exists():
            t0 = time.perf_counter()
            r = references.run_references(references.learning_off(sc) if kind == 'off' else sc,
                                          specs, law=law, limit=LEARNING_LIMIT)
            _save(path, r)
            computed += 1
            if stream is not None:
                stream.write(f'study: learning table: {label} on {len(specs)} references, '
                             f'{time.perf_counter() - t0:.1f} s\n')
        done[label] = dict(np.load(path))
    return {'references': refs, 'columns': done, 'computed': computed}


def meets_target(on: float, off: float, violations: int) -> bool:
    """The learning target on a held-out reference: late RMS at least 20x below learning off
    or below 2 mm, whichever is larger; never above learning off; no violations."""
    return bool(on <= max(off / 20.0, 2e-3) and on <= off and violations == 0)


def learning_rows(learning: dict) -> list:
    """One row per model-free law and reference: its late RMS with learning on and off, ctc's,
    the gain off/on, the violations and whether the learning target is met."""
    cols = learning['columns']
    rows = []
    for law in [c for c in cols if c in MODEL_FREE_LAWS]:
        on, off, ctc = cols[law], cols[f'{law}-off'], cols['ctc']
        for i, (name, _) in enumerate(learning['references']):
            a, b = float(on['late_rms'][i]), float(off['late_rms'][i])
            rows.append({'law': law, 'reference': name, 'kind': name.split('-')[0],
                         'late_rms': a, 'late_rms_off': b,
                         'late_rms_ctc': float(ctc['late_rms'][i]),
                         'gain': b / a if a > 0 else math.inf,
                         'violations': int(on['violations'][i]),
                         'violations_off': int(off['violations'][i]),
                         'violations_ctc': int(ctc['violations'][i]),
                         'meets_target': meets_target(a, b, int(on['violations'][i]))})
    return rows


def learning_markdown(spec: StudySpec, rows: list, duration: float) -> str:
    held = {0: ' Seed 0 draws the references `general-lattice` was tuned on: use another '
                'seed for held-out references.',
            1: ' Seed 1 draws the references the `general` preset was chosen on: seed 2 '
               'holds references out.'}.get(spec.seed, '')
    lines = [f'## learning: late RMS ‖z‖ (the last {min(4.0, duration):g} s of {duration:g} s), '
             f'{spec.learning} references of seed {spec.seed}, start on the reference, effort '
             f'limits '
             f'{LEARNING_LIMIT:g}, no noise or disturbance; off = the same law with the '
             f"paper's leaky NN, ctc = computed torque with the true model.{held}", '',
             '| law | reference | learning on [m] | learning off [m] | off / on | ctc [m] | '
             'violations on / off / ctc | target |', '|---|---|---|---|---|---|---|---|']
    for r in rows:
        lines.append(f'| {r["law"]} | {r["reference"]} | {r["late_rms"]:.3g} | '
                     f'{r["late_rms_off"]:.3g} | {r["gain"]:.3g}× | {r["late_rms_ctc"]:.2g} | '
                     f'{r["violations"]} / {r["violations_off"]} / {r["violations_ctc"]} | '
                     f'{"met" if r["meets_target"] else "**not met**"} |')
    met = sum(r['meets_target'] for r in rows)
    lines += ['', f'Target (≤ max(off / 20, 2 mm), ≤ off, 0 violations) met on {met} of '
                  f'{len(rows)}.']
    return '\n'.join(lines) + '\n'


def _save(path: Path, data: dict) -> None:
    tmp = path.with_name(path.name + f'.tmp{os.getpid()}.npz')
    np.savez(tmp, **data)
    os.replace(tmp, path)                # a chunk file is whole or absent


def _chunk_path(out: Path, law: str, index: int) -> Path:
    return out / 'chunks' / f'{law}-{index:05d}.npz'


def _check_manifest(out: Path, spec: StudySpec) -> None:
    (out / 'chunks').mkdir(parents=True, exist_ok=True)
    man = out / 'study.json'
    if man.exists():
        old = json.loads(man.read_text())
        if old.get('compiled') in ('c', 'numba'):      # written before numba was removed
            old['compiled'] = True
        if old != spec.key():
            diff = {k: (old.get(k), v) for k, v in spec.key().items() if old.get(k) != v}
            raise ValueError(f'{out} holds a study with other settings (was, now): {diff}; '
                             'use another --out or the same settings to resume')
    else:
        driver.write_json(man, spec.key())


def run_study(spec: StudySpec, laws, out: Path, engine: str = 'local', address=None,
              stream=None) -> dict:
    """Run (or resume) the study into ``out``; returns {law: per-run arrays} and the count of
    chunks computed now (``computed``)."""
    laws = list(laws)
    for law in laws:
        if law not in LAWS:
            raise ValueError(f'law must be one of {list(LAWS)}, got {law!r}')
    out = Path(out)
    _check_manifest(out, spec)
    todo = [(law, i) for law in laws for i in range(spec.chunks)
            if not _chunk_path(out, law, i).exists()]
    sc = study_scenario(spec)
    bar = ProgressBar(stream, len(laws) * spec.chunks, sc.duration) if stream else None
    if bar:
        bar.done = len(laws) * spec.chunks - len(todo)
        bar.draw()
        if not todo:                 # all resumed: no finish_chunk will end the line
            stream.write('\n')
    if engine == 'local':
        for law, i in todo:
            cb = bar.chunk(f'{law} runs {i * spec.chunk + 1}-'
                           f'{min((i + 1) * spec.chunk, spec.runs)}') if bar else None
            _save(_chunk_path(out, law, i), run_chunk(spec, law, i, cb))
            if bar:
                bar.finish_chunk()
    elif engine == 'dask':
        _run_on_dask(spec, todo, out, address, bar)
    else:
        raise ValueError(f'engine must be one of {list(ENGINES)}, got {engine!r}')
    results = {}
    for law in laws:
        parts = [dict(np.load(_chunk_path(out, law, i))) for i in range(spec.chunks)]
        res = {k: np.concatenate([p[k] for p in parts]) for k in RUN_KEYS + ('step_seconds',)}
        # chunks saved before 'diverged' existed: none of their runs diverged (it raised)
        res['diverged'] = np.concatenate([p['diverged'] if 'diverged' in p else
                                          np.zeros(p['violations'].shape, dtype=bool)
                                          for p in parts])
        for k in ('track_t', 'track_x', 'track_x_ref'):
            res[k] = parts[0][k]
        results[law] = res
    learning = run_learning(spec, laws, out, stream)
    return {'results': results, 'computed': len(todo), 'learning': learning}


def _run_on_dask(spec: StudySpec, todo, out: Path, address, bar) -> None:
    """Send each chunk to a Dask cluster as one task; save each result as it arrives.

    ``address``: the scheduler of an existing cluster (``tcp://host:8786``); None starts a
    local one for this study, bound to 127.0.0.1 (no traffic beyond loopback).
    """
    if not todo:
        return
    from distributed import Client, LocalCluster, as_completed
    cluster = None
    if address is None:
        cluster = LocalCluster(host='127.0.0.1', n_workers=min(len(todo), os.cpu_count() or 1),
                               threads_per_worker=1, processes=True, dashboard_address=None)
        address = cluster.scheduler_address
    try:
        with Client(address) as client:
            futures = {client.submit(run_chunk, spec, law, i, pure=False): (law, i)
                       for law, i in todo}
            for fut in as_completed(futures):
                law, i = futures[fut]
                _save(_chunk_path(out, law, i), fut.result())
                if bar:
                    bar.label = f'{law} chunk {i + 1} (dask)'
                    bar.finish_chunk()
    finally:
        if cluster is not None:
            cluster.close()


def cvar(values, alpha: float = 0.5) -> float:
    """Mean of the worst (largest) share alpha of the values (CVaR_alpha, upper tail)."""
    v = np.sort(np.asarray(values, dtype=float))[::-1]
    k = max(1, int(math.ceil(alpha * v.size)))
    return float(np.mean(v[:k]))


def summarise(results: dict) -> dict:
    table = {}
    for law, r in results.items():
        us = r['step_seconds'][1:] * 1e6          # the first step sets nothing up twice
        table[law] = {
            'runs': int(r['rms_z'].size),
            'rms_z_median': float(np.median(r['rms_z'])),
            'rms_z_cvar50': cvar(r['rms_z'], 0.5),
            'rms_z_late_median': float(np.median(r['rms_z_late'])),
            'max_z_worst': float(np.max(r['max_z'])),
            'violation_rate': float(np.mean(r['violations'] > 0)),
            'violation_samples': int(np.sum(r['violations'])),
            'min_margin_worst': float(np.min(r['min_margin'])),
            'min_margin_median': float(np.median(r['min_margin'])),
            'peak_tau_median': float(np.median(r['peak_tau'])),
            'peak_tau_worst': float(np.max(r['peak_tau'])),
            'rms_tau_median': float(np.median(r['rms_tau'])),
            'saturation_time_mean': float(np.mean(r['saturation_time'])),
            'diverged_runs': int(np.count_nonzero(r['diverged'])) if 'diverged' in r else 0,
            'step_us_median': float(np.median(us)),
            'step_us_p99': float(np.percentile(us, 99)),
        }
    return table


_COLUMNS = (('law', '{}'), ('RMS ‖z‖ median [m]', '{:.3g}'), ('CVaR₀.₅ RMS [m]', '{:.3g}'),
            ('late RMS median [m]', '{:.2g}'), ('max ‖z‖ [m]', '{:.3g}'),
            ('violation rate', '{:.0%}'), ('violation samples', '{:,}'),
            ('min margin', '{:.3f}'), ('peak τ median', '{:.0f}'), ('RMS τ median', '{:.1f}'),
            ('saturated [s]', '{:.2f}'), ('step µs median / p99', '{}'))


def table_markdown(table: dict) -> str:
    lines = ['| ' + ' | '.join(c for c, _ in _COLUMNS) + ' |',
             '|' + '---|' * len(_COLUMNS)]
    for law, m in table.items():
        vals = [law, m['rms_z_median'], m['rms_z_cvar50'], m['rms_z_late_median'],
                m['max_z_worst'], m['violation_rate'], m['violation_samples'],
                m['min_margin_worst'], m['peak_tau_median'], m['rms_tau_median'],
                m['saturation_time_mean'],
                f'{m["step_us_median"]:.1f} / {m["step_us_p99"]:.1f}']
        lines.append('| ' + ' | '.join(f.format(v) for (_, f), v in zip(_COLUMNS, vals)) + ' |')
    gone = [f'{law} {m["diverged_runs"]} of {m["runs"]}' for law, m in table.items()
            if m.get('diverged_runs')]
    if gone:
        lines += ['', f'Runs whose plant state diverged (held there from then on, counted with '
                      f'their violations): {", ".join(gone)}.']
    return '\n'.join(lines) + '\n'


def write_outputs(out: Path, spec: StudySpec, results: dict, meta: dict,
                  learning: dict | None = None) -> dict:
    out = Path(out)
    sc = study_scenario(spec)
    draws = _draws(spec, sc)
    table = summarise(results)
    nj = draws['d'].shape[1]
    header = ['law', 'run', 'kind', 'x0_1', 'x0_2', 'x0_3', 'payload',
              *[f'd_{j + 1}' for j in range(nj)], 't_on', 't_off', *RUN_KEYS]
    rows = ([law, i, draws['kind'][i], *draws['x0'][i].tolist(), float(draws['payload'][i]),
             *draws['d'][i].tolist(), float(draws['t_on'][i]), float(draws['t_off'][i]),
             *[r[k][i].item() for k in RUN_KEYS]]
            for law, r in results.items() for i in range(spec.runs))
    driver.write_csv(out / 'runs.csv', header, rows)
    summary = dict(meta, scenario=sc.name, spec=spec.key(), duration=sc.duration,
                   effort_limit=sc.controller_params.effort_limit.tolist(), laws=table)
    text = table_markdown(table)
    if learning is not None:
        rows = learning_rows(learning)
        summary['learning'] = {'effort_limit': LEARNING_LIMIT, 'window': min(4.0, sc.duration),
                               'rows': rows,
                               'references': dict(learning['references'])}
        text += '\n' + learning_markdown(spec, rows, sc.duration)
    if spec.reference == 'suite':
        summary['references'] = dict(run_references(spec))
    driver.write_json(out / 'summary.json', summary)
    head = (f'{sc.name}, {spec.runs} runs of {sc.duration:g} s, reference {spec.reference}, '
            f'effort_limit {sc.controller_params.effort_limit.tolist()}, seed {spec.seed}\n\n')
    (out / 'table.md').write_text(head + text)
    _figure(out / 'figure.png', sc, spec, results, table)
    return summary


def _figure(path: Path, sc: Scenario, spec: StudySpec, results: dict, table: dict) -> None:
    plt = driver.pyplot()
    laws = list(results)
    fig = plt.figure(figsize=(13, 8.5))
    gs = fig.add_gridspec(2, 6)
    ax = fig.add_subplot(gs[0, 0:2])
    ax.boxplot([results[k]['rms_z'] for k in laws], tick_labels=laws)
    ax.set_yscale('log')
    ax.set_ylabel('RMS ‖z‖ over the run [m]')
    ax.set_title('(a) tracking error')
    ax = fig.add_subplot(gs[0, 2:4])
    ax.boxplot([results[k]['min_margin'] for k in laws], tick_labels=laws)
    ax.axhline(0.0, color='r', lw=1, label='the bound |x_i - c_i| = kc_i')
    floor = -1.0                  # far outside is far outside: show the count, not the scale
    for j, k in enumerate(laws, start=1):
        below = int(np.count_nonzero(results[k]['min_margin'] < floor))
        if below:
            ax.annotate(f'{below} below -1', (j, floor), xytext=(0, 4),
                        textcoords='offset points', ha='center', fontsize=8, color='C3')
    lo = min(float(np.min(results[k]['min_margin'])) for k in laws)
    ax.set_ylim(max(lo, floor) - 0.05, 1.0)
    ax.set_ylabel('min over t, i of 1 - |x_i - c_i| / kc_i')
    ax.set_title('(b) minimum barrier margin')
    ax.legend(loc='upper right', fontsize=8)
    ax = fig.add_subplot(gs[0, 4:6])
    rates = [table[k]['violation_rate'] for k in laws]
    bars = ax.bar(laws, rates, color=['C2' if r == 0 else 'C3' for r in rates])
    for b, k in zip(bars, laws):
        ax.annotate(f'{table[k]["violation_rate"]:.0%}', (b.get_x() + b.get_width() / 2,
                    b.get_height()), ha='center', va='bottom', fontsize=9)
    ax.set_ylim(0, 1.08)
    ax.set_ylabel('share of runs that left the box')
    ax.set_title('(c) violation rate')
    kc = sc.controller_params.kc
    center = sc.controller_params.box_center
    first = results[laws[0]]
    for i in range(3):
        ax = fig.add_subplot(gs[1, 2 * i:2 * i + 2])
        t = first['track_t']
        ax.plot(t, first['track_x_ref'][:, i], 'k--', lw=1, label='x_d')
        for k in laws:
            ax.plot(t, results[k]['track_x'][:, i], lw=1, label=k)
        for s in (1, -1):
            ax.axhline(center[i] + s * kc[i], color='r', lw=1)
        ax.set_xlabel('t [s]')
        ax.set_ylabel(f'x{i + 1} [m]')
        ax.set_title(f'({"def"[i]}) run 0, axis {i + 1}, bounds {center[i]:g} ± {kc[i]:g}')
        if i == 0:
            ax.legend(fontsize=7, ncol=2, loc='lower right')
    lim = sc.controller_params.effort_limit
    lim_s = f'{lim[0]:g}' if np.all(lim == lim[0]) else '/'.join(f'{v:g}' for v in lim)
    fig.suptitle(f'{sc.name}: {spec.runs} runs × {sc.duration:g} s, reference '
                 f'{spec.reference}, effort_limit {lim_s}, same draws for every law')
    driver.save_figure(fig, path, dpi=100)


def main(argv=None) -> int:
    ap = driver.parser('study', __doc__)
    ap.add_argument('--laws', default=','.join(LAWS),
                    help=f'comma-separated, of {",".join(LAWS)} (default all)')
    ap.add_argument('--runs', type=int, default=100, help='Monte Carlo runs (default 100)')
    ap.add_argument('--out', type=Path, required=True, help='output directory (resumable)')
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--chunk', type=int, default=100, help='runs simulated together (100)')
    ap.add_argument('--duration', type=float, default=None, help='run length [s]')
    driver.add_limit_argument(ap)
    driver.add_noise_argument(ap)
    ap.add_argument('--reference', default='scenario', choices=REFERENCES)
    ap.add_argument('--learning', type=int, default=LEARNING_REFS,
                    help='--reference suite: references in the learning table (default '
                         f'{LEARNING_REFS}; 0: none)')
    ap.add_argument('--engine', default='local', choices=ENGINES,
                    help='local (default, in this process) or dask (one task per chunk)')
    ap.add_argument('--address', default=None,
                    help='--engine dask: the scheduler of an existing cluster, e.g. '
                         'tcp://10.0.0.5:8786 (default: a local cluster on 127.0.0.1)')
    ap.add_argument('--compiled', action='store_true',
                    help='run the iblf chunks on the compiled C engine (agrees with the '
                         'numpy path to about 1e-9)')
    ap.add_argument('--compiled-engine', choices=('c', 'numba'), default=None,
                    help='implies --compiled; c is the one compiled engine (numba, the '
                         'removed engine\'s name, runs c)')
    a = ap.parse_args(argv)
    laws = [s.strip() for s in a.laws.split(',') if s.strip()]
    bad = [k for k in laws if k not in LAWS]
    if bad or not laws:
        print(f'study: --laws must name some of {",".join(LAWS)}, got {a.laws!r}',
              file=sys.stderr)
        return 2
    try:
        a.limit = driver.default_limit(a.limit, a.scenario)
        spec = StudySpec(a.scenario, a.runs, a.seed, a.chunk, a.duration, a.limit,
                         tuple(a.noise), a.reference,
                         bool(a.compiled or a.compiled_engine), a.learning)
        sc = study_scenario(spec)
    except (ScenarioError, ValueError) as exc:
        print(f'study: {exc}', file=sys.stderr)
        return 2
    print(f'study: {sc.name}, laws {",".join(laws)}, {a.runs} runs of {sc.duration:g} s in '
          f'{spec.chunks} chunk(s) each, reference {a.reference}', file=sys.stderr)
    t0 = time.perf_counter()
    build_errors = ()
    if spec.compiled:
        from .engine import clib
        build_errors = (clib.CompilerNotFoundError, clib.CompileError, clib.LayoutError)
    try:
        res = run_study(spec, laws, a.out, a.engine, a.address, stream=sys.stderr)
    except ValueError as exc:
        print(f'study: {exc}', file=sys.stderr)
        return 2
    except build_errors as exc:         # --compiled without a usable C engine
        print(f'\nstudy: --compiled: {exc}', file=sys.stderr)
        return 2
    wall = time.perf_counter() - t0
    steps = driver.robot_steps(sc, res['computed'] * spec.chunk)
    meta = {'wall_time': wall, 'chunks_computed': res['computed'],
            'robot_steps_per_second': steps / wall if res['computed'] else None,
            'command': driver.command_line('study', argv)}
    write_outputs(a.out, spec, res['results'], meta, res['learning'])
    print((a.out / 'table.md').read_text())
    print(f'study: wrote {a.out}/table.md, summary.json, runs.csv, figure.png '
          f'({res["computed"]} chunk(s) computed, {wall:.0f} s wall)', file=sys.stderr)
    return 0


if __name__ == '__main__':
    sys.exit(main())
