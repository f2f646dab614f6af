"""A suite of seeded random references, and the learning table (issue 18).

``suite(seed, per_kind)`` draws smooth references of four kinds, each inside the box by the
exact check of the scenario loader (``ibnlf_ros.core.reference.check_inside``, at 0.9 kc) and
outside the RRP arm's keep-out cylinder (sqrt(x2^2 + x3^2) >= R_MIN, checked on a 1 ms grid over
the run; the arm is singular at l1 = 0.3 m and its safety wall starts at 1.5 l1):

- ``circle``: a circle in the (x2, x3) plane, radius 0.5 .. 1.0 m, centre up to 0.3 m off the
  axis, x1 in [-0.1, 0.1] m, angular speed 0.8 .. 3.2 rad/s, either direction;
- ``lissajous``: x2 and x3 sinusoids of different frequencies (ratios 1:2, 2:3, 3:2, 2:1,
  base 0.6 .. 1.4 rad/s) about a centre off the axis;
- ``3axis``: a circle or an ellipse in (x2, x3) and x1 = c1 + A1 sin(w1 t + phi), A1 up to 0.15
  m, w1 unrelated to the plane's frequency (every axis moves, the path does not close);
- ``tour``: waypoints (rest-to-rest quintic segments of 0.9 .. 1.8 s) at random points of the
  annulus, all three axes.

``learning_table(scenarios, refs, ...)`` runs, on every reference (the arm starting on it, at
rest where the reference is at rest), each scenario's law, the same law with learning off (the
paper's NN: 512 nodes at 0, eta^2 = 25, Gamma = 100, sigma = 1: its weights leak within 10 ms)
and computed torque with the true model (``ctc``), and returns late RMS ||z|| (the last 4 s,
``simulate_batch``'s late window) and box violations. All references of one law run as one batch
(``simulate_batch``, one robot per reference). ``python -m ibnlf_ros.offline.references``
prints the table.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time

import numpy as np

from ibnlf_ros.core.reference import check_inside, make_reference
from ibnlf_ros.scenario import Scenario, load_scenario

__all__ = ['KINDS', 'R_MIN', 'suite', 'for_runs', 'fits_suite', 'with_references',
           'learning_off', 'run_references', 'learning_table', 'format_table', 'main']

KINDS = ('circle', 'lissajous', '3axis', 'tour')
R_MIN = 0.5              # [m] every reference keeps sqrt(x2^2 + x3^2) >= R_MIN
INSIDE = 0.9             # every reference keeps |x_d,i| < INSIDE kc_i
KC = np.array([0.25, 1.3, 1.3])          # the paper's box (36); the suite is drawn for it
# learning off: the paper's NN and adaptation (paper.yaml)
PAPER_NN = {'nn.nodes': 512, 'nn.centers': 'literal', 'nn.width': 25.0,
            'nn.input_scale': [1.0] * 12, 'nn.basis': 'rbf', 'gamma': [100.0] * 3,
            'sigma': [1.0] * 3}


def _sinusoid(offset, sin_amp, cos_amp, omega) -> dict:
    return {'type': 'sinusoid', 'offset': list(map(float, offset)),
            'sin_amplitude': list(map(float, sin_amp)),
            'cos_amplitude': list(map(float, cos_amp)), 'omega': list(map(float, omega))}


def _draw(kind: str, rng: np.random.Generator) -> dict:
    if kind == 'circle':
        R = rng.uniform(0.5, 1.0)
        c = rng.uniform(-0.3, 0.3, 2)
        w = rng.uniform(0.8, 3.2) * rng.choice([-1.0, 1.0])
        return _sinusoid([rng.uniform(-0.1, 0.1), *c], [0, 0, R], [0, R, 0], [w, w, w])
    if kind == 'lissajous':
        ratio = [(1, 2), (2, 3), (3, 2), (2, 1)][rng.integers(4)]
        base = rng.uniform(0.6, 1.4)
        ang = rng.uniform(0, 2 * math.pi)
        c = 0.75 * np.array([math.cos(ang), math.sin(ang)])
        a2, a3 = rng.uniform(0.2, 0.45, 2)
        ph = rng.uniform(0, 2 * math.pi, 2)
        w2, w3 = base * ratio[0], base * ratio[1]
        return _sinusoid([rng.uniform(-0.1, 0.1), *c],
                         [0, a2 * math.cos(ph[0]), a3 * math.cos(ph[1])],
                         [0, a2 * math.sin(ph[0]), a3 * math.sin(ph[1])], [1.0, w2, w3])
    if kind == '3axis':
        R2, R3 = rng.uniform(0.55, 0.95, 2)
        c = rng.uniform(-0.2, 0.2, 2)
        w = rng.uniform(0.8, 2.5) * rng.choice([-1.0, 1.0])
        a1 = rng.uniform(0.05, 0.15)
        w1 = rng.uniform(0.7, 3.0)
        ph = rng.uniform(0, 2 * math.pi)
        return _sinusoid([rng.uniform(-0.05, 0.05), *c],
                         [a1 * math.cos(ph), 0, R3], [a1 * math.sin(ph), R2, 0], [w1, w, w])
    if kind == 'tour':
        n = 24
        pts, times, t = [], [], 0.0
        for _ in range(n):
            r, th = rng.uniform(0.6, 1.1), rng.uniform(0, 2 * math.pi)
            pts.append([rng.uniform(-0.15, 0.15), r * math.cos(th), r * math.sin(th)])
            times.append(t)
            t += rng.uniform(0.9, 1.8)
        return {'type': 'waypoints', 'waypoint_times': times,
                'waypoints': [v for p in pts for v in p]}
    raise ValueError(f'kind must be one of {KINDS}, got {kind!r}')


def _acceptable(spec: dict, duration: float) -> bool:
    ref = make_reference(spec)
    try:
        check_inside(ref, INSIDE * KC, 0.0, duration)
    except ValueError:
        return False
    grid = np.arange(0.0, duration + 1e-9, 1e-3)
    for k in range(0, grid.size, 200):       # in 0.2 s pieces: most rejections come early
        x, _, _ = ref.sample(grid[k:k + 200])
        if np.min(np.hypot(x[:, 1], x[:, 2])) < R_MIN:
            return False
    return True


def suite(seed: int = 0, per_kind: int = 2, kinds=KINDS, duration: float = 20.0) -> list:
    """[(name, reference parameters)]: ``per_kind`` accepted draws of each kind, seeded."""
    out = []
    for k, kind in enumerate(kinds):
        rng = np.random.default_rng([seed, k])
        got = 0
        while got < per_kind:
            spec = _draw(kind, rng)
            if _acceptable(spec, duration):
                out.append((f'{kind}-{seed}.{got}', spec))
                got += 1
    return out


def for_runs(seed: int, runs: int, duration: float = 20.0) -> list:
    """[(name, reference parameters)] of ``runs`` runs: run i gets kind KINDS[i % 4] and draw
    i // 4 of that kind from ``suite(seed)``, so the reference of a run depends on the seed,
    its index and the duration only, never on how many runs there are."""
    if not isinstance(runs, int) or runs < 0:
        raise ValueError(f'runs must be an integer >= 0, got {runs!r}')
    per = suite(seed, math.ceil(runs / len(KINDS)), KINDS, duration) if runs else []
    n = len(per) // len(KINDS)
    return [per[(i % len(KINDS)) * n + i // len(KINDS)] for i in range(runs)]


def fits_suite(sc: Scenario) -> str | None:
    """Why the suite cannot run on ``sc`` (it is drawn for the RRP arm in the paper's box,
    about the origin), or None."""
    p = sc.controller_params
    if sc.controller.get('robot', 'rrp') != 'rrp' or sc.plant.get('model', 'rrp') != 'rrp':
        return (f'the reference suite is drawn for the RRP arm; scenario {sc.name} has robot '
                f'{sc.controller.get("robot")!r}, plant model {sc.plant.get("model", "rrp")!r}')
    if not (np.allclose(p.kc, KC) and not np.any(p.box_center)):
        return (f'the reference suite is drawn for the box kc = {KC.tolist()} about the origin '
                f'(36); scenario {sc.name} has kc = {p.kc.tolist()}, box_center = '
                f'{p.box_center.tolist()}')
    return None


def with_references(sc: Scenario, specs) -> Scenario:
    """``sc`` with one reference per robot of a batch (``specs``: reference parameters, each
    merged over the scenario's own)."""
    return _Stacked(sc.name, sc.path, sc.duration, sc.controller, sc.plant, sc.reference,
                    refs=tuple(dict(sc.reference, **s) for s in specs))


def learning_off(sc: Scenario) -> Scenario:
    """The same law and gains with the paper's leaky NN (no learning to speak of): every nn.*
    parameter at its default, then the paper's NN, Gamma and sigma, adapting at any error as
    the paper's (adaptation_max_error 0, which general sets to 0.1 m)."""
    from ibnlf_ros.params.controller import CONTROLLER_SCHEMA
    nn = {p.name: p.default for p in CONTROLLER_SCHEMA if p.name.startswith('nn.')}
    return dataclasses.replace(sc, controller=dict(sc.controller, **{**nn, **PAPER_NN},
                                                   adaptation_max_error=0.0),
                               name=f'{sc.name}-off')


@dataclasses.dataclass(frozen=True)
class _Stacked(Scenario):
    """A scenario whose reference is one reference per robot of the batch."""
    refs: tuple = ()

    def make_reference(self):
        return _StackedReference([make_reference(r) for r in self.refs])


class _StackedReference:
    def __init__(self, refs) -> None:
        self.refs = refs

    def sample(self, t):
        parts = [r.sample(t) for r in self.refs]
        return tuple(np.stack([p[i] for p in parts]) for i in range(3))


def _start_on(sc: Scenario, specs) -> tuple[np.ndarray, np.ndarray]:
    kin = sc.kinematics
    x, dx = [], []
    for s in specs:
        xd, dxd, _ = make_reference(s).sample(0.0)
        x.append(xd)
        dx.append(dxd)
    q0 = kin.ik(np.array(x) - 0.0)
    dq0 = np.linalg.solve(kin.jacobian(q0), np.array(dx)[..., None])[..., 0]
    return q0, dq0


def run_references(sc: Scenario, specs, law: str = 'iblf', window: float = 4.0,
                   limit: float | None = 1000.0) -> dict:
    """Late RMS ||z|| (N,) and violations (N,) of ``sc``'s law on each reference."""
    from .simulate import simulate_batch
    plant = dict(sc.plant)
    ctrl = dict(sc.controller)
    if limit is not None:
        plant['effort_limit'] = [float(limit)] * 3
        ctrl['effort_limit'] = [float(limit)] * 3
    st = with_references(dataclasses.replace(sc, controller=ctrl, plant=plant), specs)
    q0, dq0 = _start_on(st, specs)
    log = simulate_batch(st, q0=q0, dq0=dq0, record=False, law=law, freeze_diverged=True)
    s = log['summary']
    late = np.sqrt(np.sum(s['sum_sq_z_late'], axis=-1) / max(s['late_samples'], 1))
    late = np.where(s['diverged'], np.inf, late)
    return {'late_rms': late, 'violations': s['violations'], 'diverged': s['diverged']}


def learning_table(scenarios, specs, duration: float = 20.0, window: float = 4.0,
                   limit: float | None = 1000.0, progress=None) -> dict:
    """{column: {reference: late RMS ||z||}} for off (per scenario), each scenario and ctc,
    plus the violations of each column; ``scenarios`` names or Scenario objects."""
    scs = [load_scenario(s, duration) if isinstance(s, str) else s.with_duration(duration)
           for s in scenarios]
    names = [n for n, _ in specs]
    refs = [r for _, r in specs]
    cols, viol = {}, {}
    jobs = []
    for sc in scs:
        jobs += [(f'{sc.name}-off', learning_off(sc), 'iblf'), (sc.name, sc, 'iblf')]
    jobs.append(('ctc', scs[0], 'ctc'))
    done = []                  # (controller, law, result): an identical run is not repeated
    for label, sc, law in jobs:
        t0 = time.perf_counter()
        r = next((res for c, lw, res in done if c == sc.controller and lw == law), None)
        if r is None:
            r = run_references(sc, refs, law=law, window=window, limit=limit)
            done.append((sc.controller, law, r))
        cols[label] = dict(zip(names, r['late_rms'].tolist()))
        viol[label] = dict(zip(names, r['violations'].tolist()))
        if progress is not None:
            progress(f'{label}: {time.perf_counter() - t0:.1f} s')
    return {'late_rms': cols, 'violations': viol, 'references': dict(specs)}


def format_table(table: dict) -> str:
    cols = list(table['late_rms'])
    refs = list(next(iter(table['late_rms'].values())))
    head = '| reference | ' + ' | '.join(cols) + ' |'
    lines = [head, '|' + '---|' * (len(cols) + 1)]
    for r in refs:
        cells = []
        for c in cols:
            v, n = table['late_rms'][c][r], table['violations'][c][r]
            cells.append(f'{v:.2e}' + (f' ({n} viol.)' if n else ''))
        lines.append(f'| {r} | ' + ' | '.join(cells) + ' |')
    return '\n'.join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog='references', description=__doc__.split('\n\n')[0])
    ap.add_argument('scenarios', nargs='+', help='scenario names or files (e.g. tuned general)')
    ap.add_argument('--seed', type=int, default=1)
    ap.add_argument('--per-kind', type=int, default=2)
    ap.add_argument('--kinds', default=','.join(KINDS))
    ap.add_argument('--duration', type=float, default=20.0)
    ap.add_argument('--limit', type=float, default=1000.0)
    a = ap.parse_args(argv)
    specs = suite(a.seed, a.per_kind, a.kinds.split(','), a.duration)
    table = learning_table(a.scenarios, specs, a.duration, limit=a.limit,
                           progress=lambda m: print(m, file=sys.stderr))
    print(format_table(table))
    return 0


if __name__ == '__main__':
    sys.exit(main())
