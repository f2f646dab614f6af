"""Learn once, reuse: does a warm start from weights learned on another reference help?

The measurement (docs/scenarios.md, "Learned weights"): on each reference of the suite
(``ibnlf_ros.offline.references.suite``; the arm starting on it, effort limits ``--limit``),

1. learn: a ``--learn`` s run (20 s) from W_hat(0) = weight_initial; its final weights are
   saved to a file (``ibnlf_ros.core.weights``) and read back with the identity check, as the
   node's ``weights_file`` would read them;
2. reuse: every *other* reference starts from those weights, and from zero, and the RMS
   ||z|| over the first ``--window`` s (4 s) of the two starts is compared. Each reference
   also starts from its own weights (``rms_own``, ``ratio_own``): the best a warm start can
   give there, against which the pairs can be read.

The runs of phase 2 last ``--window`` s: the loop is causal, so they are the first
``--window`` s of a 20 s run. All runs of a phase go as one batch (``simulate_batch``, numpy:
one robot per reference and start). The target of the general preset: the warm start halves
that RMS (``ratio`` = warm / zero <= 0.5) for every pair.

``--learn-on others`` starts each reference instead from weights learned on all the other
references in turn (``learn`` s each, one run after the other): more of the box and more
directions of motion than one reference covers.

``python -m ibnlf_ros.offline.warmstart [SCENARIO] [--seed 1] [--per-kind 1] [--set KEY=VALUE]``
prints the JSON (the pairs, the ratios, their median and worst, ``target_met``). ``--set``
(repeatable) overrides one controller parameter of the scenario, its value read as YAML
(``general-lattice --set nn.basis=regressor_shared --set gamma=[1000,1000,1000]``): a variant
of a preset measured without copying its file.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ibnlf_ros.core.weights import read_weights, write_weights
from ibnlf_ros.scenario import Scenario, load_scenario

from ..params import yamlfile
from .references import KINDS, _Stacked, _start_on, suite
from .simulate import scenario_weights_identity, simulate_batch

__all__ = ['warm_start_table', 'with_settings', 'main', 'TARGET_RATIO']

TARGET_RATIO = 0.5         # the warm start halves the RMS of the first window


def _stacked(sc: Scenario, specs, duration: float, limit: float | None) -> Scenario:
    plant, ctrl = dict(sc.plant), dict(sc.controller)
    if limit is not None:
        plant['effort_limit'] = [float(limit)] * 3
        ctrl['effort_limit'] = [float(limit)] * 3
    return _Stacked(sc.name, sc.path, float(duration), ctrl, plant, sc.reference,
                    refs=tuple(dict(sc.reference, **s) for s in specs))


def _run(sc: Scenario, specs, duration: float, limit, weights=None, keep: bool = False):
    st = _stacked(sc, specs, duration, limit)
    q0, dq0 = _start_on(st, specs)
    return simulate_batch(st, q0=q0, dq0=dq0, record=False, initial_weights=weights,
                          keep_weights=keep)


def _learn_on_others(sc: Scenario, refs, learn: float, limit, say) -> dict:
    """For each reference j, the weights of one run through all the others in turn (``learn``
    s on each, in the suite's order, each from where the previous one left the weights, the
    arm starting on each): {'W': (N, 3, l), 'p_hat': (N, 3)}, one chain per j, all chains as
    one batch."""
    n = len(refs)
    orders = [[i for i in range(n) if i != j] for j in range(n)]
    weights = None
    for k in range(n - 1):
        t0 = time.perf_counter()
        log = _run(sc, [refs[orders[j][k]] for j in range(n)], learn, limit, weights=weights,
                   keep=True)
        weights = (log['final_weights']['W'], log['final_weights']['p_hat'])
        say(f'chains, reference {k + 1} of {n - 1} ({learn:g} s): '
            f'{time.perf_counter() - t0:.1f} s')
    return {'W': weights[0], 'p_hat': weights[1]}


def warm_start_table(scenario: str | Scenario = 'general', seed: int = 1, per_kind: int = 1,
                     kinds=KINDS, learn: float = 20.0, window: float = 4.0,
                     limit: float | None = 1000.0, directory: Path | None = None,
                     progress=None, learn_on: str = 'one') -> dict:
    """Learn on each reference, start every other one from those weights and from zero;
    the RMS ||z|| over the first ``window`` s of both (see the module docstring).
    ``learn_on='others'``: each reference starts instead from weights learned on all the
    others in turn (``_learn_on_others``), beside the zero start."""
    if learn_on not in ('one', 'others'):
        raise ValueError(f"learn_on must be 'one' or 'others', got {learn_on!r}")
    sc = load_scenario(scenario) if isinstance(scenario, str) else scenario
    specs = suite(seed, per_kind, kinds, learn)
    names = [n for n, _ in specs]
    refs = [r for _, r in specs]
    n = len(specs)
    if n < 2:
        raise ValueError(f'a warm start needs at least 2 references, got {n}')
    say = progress or (lambda m: None)
    t0 = time.perf_counter()
    log = _run(sc, refs, learn, limit, keep=True)
    s = log['summary']
    late = np.sqrt(np.sum(s['sum_sq_z_late'], -1) / max(s['late_samples'], 1))
    say(f'learned on {n} references ({learn:g} s): {time.perf_counter() - t0:.1f} s')
    identity = scenario_weights_identity(sc)
    chains = _learn_on_others(sc, refs, learn, limit, say) if learn_on == 'others' else None
    tmp = None
    if directory is None:
        tmp = tempfile.TemporaryDirectory(prefix='ibnlf-warmstart-')
        directory = Path(tmp.name)
    directory = Path(directory)
    def through_file(path, W, p_hat, info):
        write_weights(path, W, p_hat, identity, info=info)
        w = read_weights(path, identity)                 # refused if it did not match
        return w.W, w.p_hat

    saved = [through_file(directory / f'{name}.weights.npz', log['final_weights']['W'][i],
                          log['final_weights']['p_hat'][i],
                          {'source': 'warmstart', 'reference': name, 'duration': learn})
             for i, name in enumerate(names)]
    others = None if chains is None else [
        through_file(directory / f'others-than-{name}.weights.npz', chains['W'][j],
                     chains['p_hat'][j], {'source': 'warmstart', 'references':
                                          [m for m in names if m != name], 'duration': learn})
        for j, name in enumerate(names)]
    if tmp is not None:
        tmp.cleanup()
    # phase 2: every target from zero, from its own weights (the best a warm start can do:
    # the state its own 20 s left), then from every other reference's weights
    pairs = [(None, j) for j in range(n)] + [(j, j) for j in range(n)]
    if others is None:
        pairs += [(i, j) for j in range(n) for i in range(n) if i != j]
    else:
        pairs += [(-1, j) for j in range(n)]             # -1: all the others in turn
    p = sc.controller_params
    l_ = saved[0][0].shape[1]

    def start(i, j):
        if i is None:
            return np.full((3, l_), p.weight_initial), p.p_hat_initial
        return others[j] if i == -1 else saved[i]
    W0 = np.stack([start(i, j)[0] for i, j in pairs])
    P0 = np.stack([start(i, j)[1] for i, j in pairs])
    t0 = time.perf_counter()
    log2 = _run(sc, [refs[j] for _, j in pairs], window, limit, weights=(W0, P0))
    s2 = log2['summary']
    rms = np.sqrt(s2['sum_sq_z'] / np.maximum(s2['samples'], 1))
    say(f'{len(pairs)} starts ({window:g} s): {time.perf_counter() - t0:.1f} s')
    zero = {names[j]: float(rms[k]) for k, (i, j) in enumerate(pairs) if i is None}
    own = {names[j]: float(rms[k]) for k, (i, j) in enumerate(pairs) if i == j}
    rows = []
    for k, (i, j) in enumerate(pairs):
        if i is None or i == j:
            continue
        rows.append({'learned_on': 'all others' if i == -1 else names[i], 'reference': names[j],
                     'rms_warm': float(rms[k]), 'rms_zero': zero[names[j]],
                     'ratio': float(rms[k]) / zero[names[j]],
                     'violations': int(s2['violations'][k])})
    ratios = np.array([r['ratio'] for r in rows])
    return {
        'scenario': sc.name, 'settings': _settings_of(sc), 'seed': seed,
        'per_kind': per_kind, 'learn_on': learn_on, 'learn_s': learn,
        'window_s': window, 'effort_limit': limit, 'references': names,
        'learned_late_rms': dict(zip(names, late.tolist())),
        'learn_violations': dict(zip(names, s['violations'].tolist())),
        'rms_zero': zero, 'rms_own': own,
        'ratio_own': {r: own[r] / zero[r] for r in names}, 'pairs': rows,
        'ratio_median': float(np.median(ratios)), 'ratio_worst': float(np.max(ratios)),
        'ratio_best': float(np.min(ratios)),
        'pairs_halved': int(np.count_nonzero(ratios <= TARGET_RATIO)),
        'pairs_total': int(ratios.size),
        'violations': int(sum(r['violations'] for r in rows)),
        'target_ratio': TARGET_RATIO,
        'target_met': bool(np.all(ratios <= TARGET_RATIO)),
    }


def with_settings(sc: Scenario, settings) -> Scenario:
    """``sc`` with controller parameters overridden: ``settings`` ['KEY=VALUE', ...], each
    VALUE read as YAML; the result is checked as the scenario loader checks a file."""
    over = {}
    for item in settings or ():
        key, sep, value = item.partition('=')
        if not sep or not key.strip():
            raise ValueError(f'--set takes KEY=VALUE (a controller parameter), got {item!r}')
        over[key.strip()] = yamlfile.load(value)
    if not over:
        return sc
    out = dataclasses.replace(sc, controller=dict(sc.controller, **over))
    out.controller_params                    # noqa: B018  (raises on a bad value, naming it)
    return out


def _settings_of(sc: Scenario) -> dict:
    """The parameters a warm start depends on, as the table records them."""
    p = sc.controller_params
    return {'basis': p.nn.basis, 'features': int(p.nn.feature_count(3)),
            'gamma': p.gamma.tolist(), 'sigma': p.sigma.tolist(),
            'velocity_scale': float(p.nn.velocity_scale),
            'acceleration_scale': float(p.nn.acceleration_scale),
            'friction_width': float(p.nn.friction_width),
            'factor_limit': float(p.nn.factor_limit)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog='warmstart', description=__doc__.split('\n\n')[0])
    ap.add_argument('scenario', nargs='?', default='general',
                    help='scenario name or file (default general)')
    ap.add_argument('--seed', type=int, default=1, help='suite seed (default 1: the pairs '
                    'general was chosen on; seed 2 chose nothing)')
    ap.add_argument('--per-kind', type=int, default=1)
    ap.add_argument('--kinds', default=','.join(KINDS))
    ap.add_argument('--learn', type=float, default=20.0, help='learning run [s]')
    ap.add_argument('--window', type=float, default=4.0, help='compared window [s]')
    ap.add_argument('--limit', type=float, default=1000.0, help='effort limits')
    ap.add_argument('--set', action='append', default=[], metavar='KEY=VALUE',
                    help='override a controller parameter of the scenario (repeatable)')
    ap.add_argument('--save-dir', type=Path, default=None,
                    help='keep the learned weights files here')
    ap.add_argument('--learn-on', choices=('one', 'others'), default='one',
                    help='one: each other reference of the suite (the target\'s pairs); '
                         'others: all the other references in turn, one run per reference')
    a = ap.parse_args(argv)
    sc = with_settings(load_scenario(a.scenario), a.set)
    table = warm_start_table(sc, a.seed, a.per_kind, a.kinds.split(','), a.learn,
                             a.window, a.limit, a.save_dir,
                             progress=lambda m: print(f'warmstart: {m}', file=sys.stderr),
                             learn_on=a.learn_on)
    print(json.dumps(table, indent=1))
    return 0


if __name__ == '__main__':
    sys.exit(main())
