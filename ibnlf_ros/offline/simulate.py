"""Offline closed loop: the controller core against the simulated arm, no ROS.

Same discretisation as the ROS lockstep run (docs/derivations.md, docs/scenarios.md): at each
sample t_k the measured state and the reference at t_k give the command, held while RK4 integrates
to t_k + dt. Times are integer nanoseconds, as in the header stamps of the ROS run.

``simulate SCENARIO --out DIR [--duration S]`` writes DIR/metrics.json, DIR/figure.png and
DIR/run.npz, and prints the metrics table. It exits with status 4 when the run left the box
(|x_i| >= kc_i at some sample), after printing the effort shortfall the barrier met.

Learned weights (``ibnlf_ros.core.weights``, docs/scenarios.md): ``--weights-in FILE`` starts
the law from a saved W_hat and p_hat (the scenario's ``weights_file`` when not given), refused
with status 2 and every difference named when the file belongs to another basis, law, joint
names or model; ``--weights-out FILE`` saves the final ones. Both engines take them.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

import numpy as np

from ibnlf_ros.analysis.report import format_table, write_figure, write_metrics
from ibnlf_ros.core.errors import ScenarioError
from ibnlf_ros.core.metrics import compute_metrics
from ibnlf_ros.core.weights import WeightsFileError, load_into, read_weights, write_weights
from ibnlf_ros.scenario import Scenario, load_scenario
from sim_plant.config import PlantConfig

from .progress import sim_time_printer
from .summary import RunSummary

__all__ = ['simulate', 'simulate_batch', 'metrics_of', 'left_the_box_report', 'ENGINES',
           'choose_engine', 'EXIT_LEFT_THE_BOX', 'scenario_weights_identity', 'main']


EXIT_LEFT_THE_BOX = 4      # simulate's (and demo's) exit status when a run violated the box


class _Centred:
    """A model's kinematics seen from box_center c: fk(q) - c, the same Jacobian."""

    def __init__(self, kin, center) -> None:
        self._kin, self._c = kin, np.asarray(center, dtype=float)

    def __getattr__(self, name):
        return getattr(self._kin, name)

    def fk(self, q):
        return self._kin.fk(q) - self._c

    def jacobian(self, q):
        return self._kin.jacobian(q)

    def fk_jacobian(self, q):
        x, J = self._kin.fk_jacobian(q)
        return x - self._c, J


def simulate_batch(sc: Scenario, q0=None, dq0=None, payloads=None, batch: int | None = None,
                   progress=None, record: bool = True, disturbance=None, drop_every: int = 0,
                   delay_steps: int = 0, law: str = 'iblf', track: int | None = None,
                   timing: bool = False, freeze_diverged: bool = False,
                   initial_weights=None, keep_weights: bool = False) -> dict:
    """Run N closed loops at once. q0/dq0 (N, 3), payloads (N,). Returns arrays (K, N, ...).

    ``disturbance(t) -> (N, 3)``, when given, replaces the scenario's additive joint
    disturbance (added after the effort limit, as in the plant). Faults, the same for every
    run: ``drop_every`` > 0 loses every n-th state (the command is held, the next sample sees a
    doubled dt); ``delay_steps`` gives the controller the state of that many samples before.
    Whatever ``record``, ``log['summary']`` holds per-run reductions over the whole run
    (``summary.RunSummary``): violation counts (N,), and (N, 3) peaks of |x|/kc, |tau| and the
    shortfall, sums of squares of z and tau, max |z|, the samples the law asked for more than
    the limits; ``summary.figures`` turns them into RMS figures.
    ``law`` is one of ``ibnlf_ros.core.baselines.LAWS`` (``pd`` and ``ctc`` get the true
    model, per-run payloads included). ``track`` = i keeps x and x_ref of run i in the summary
    (``track_x``, ``track_x_ref``, (K, 3)); ``timing`` keeps the wall time of each control
    step of the batch (``step_seconds``, (K,)). ``freeze_diverged``: a run whose plant state
    diverges is held there (``SimulatedArm``) instead of raising; then ``summary['diverged']``
    (N,) and ``summary['diverged_at']`` (N,) [s, NaN if not] say which and when.
    ``initial_weights`` = (W, p_hat), (3, l) and (3,) or one per run (N, 3, l) and (N, 3): the
    adaptive law starts from them instead of weight_initial and p_hat_initial (a warm start,
    ``ibnlf_ros.core.weights``); ``keep_weights`` puts the final ones in
    ``log['final_weights']`` = {'W': (N, 3, l), 'p_hat': (N, 3)}.
    """
    # imported here, not at the top: the compiled engines' processes need neither
    from ibnlf_ros.core.baselines import make_law
    from sim_plant.arm import SimulatedArm
    cfg = PlantConfig(sc.plant)
    params = sc.controller_params
    if q0 is None:
        q0s, dq0s = cfg.initial_state()
        n = batch or 1
        q0 = np.tile(q0s, (n, 1))
        dq0 = np.tile(dq0s, (n, 1))
    q0 = np.atleast_2d(q0)
    n = q0.shape[0]
    arm = SimulatedArm(cfg, q0, dq0 if dq0 is not None else np.zeros_like(q0), payloads,
                       freeze_diverged=freeze_diverged)
    kin = sc.kinematics
    if kin.n != arm.q.shape[-1]:
        raise ScenarioError(f'{sc.path}: the controller\'s model has {kin.n} joints '
                            f'{list(kin.joint_names)}, the plant\'s {arm.q.shape[-1]}')
    nj = kin.n
    center = params.box_center
    # a baseline knows only a box centred at the origin: it sees x - c and x_d - c (as the
    # iBLF does inside), which is the same law about box_center
    shift = law != 'iblf' and bool(np.any(center != 0.0))
    ctrl = make_law(law, params, _Centred(kin, center) if shift else kin, batch=n,
                    dynamics=arm.dyn)
    if (initial_weights is not None or keep_weights) and not hasattr(ctrl, 'state'):
        raise ValueError(f'law {law!r} has no weights to start from or keep')
    if initial_weights is not None:
        load_into(ctrl, *initial_weights)
    ref = sc.make_reference()
    dt_ns = int(round(cfg.dt * 1e9))
    steps = int(round(sc.duration / cfg.dt))
    keys = ('x', 'x_ref', 'z', 'omega', 'tau_x', 'weight_norms', 'p_hat', 'barrier_margin')
    log = {k: np.empty((steps + 1, n, 3)) for k in keys} if record else {}
    if record:
        for k in ('tau', 'q', 'dq', 'shortfall'):
            log[k] = np.empty((steps + 1, n, nj))
    log_flags = {k: np.empty((steps + 1, n), dtype=bool) for k in ('violation', 'saturated')}
    acc = RunSummary(n, nj, late_from=sc.duration - 4.0)
    extra = {}                 # the summary's extras: tracked run, step times, divergence
    if track is not None:
        extra['track_x'] = np.empty((steps + 1, 3))
        extra['track_x_ref'] = np.empty((steps + 1, 3))
    if timing:
        extra['step_seconds'] = np.zeros(steps + 1)
    if disturbance is not None:
        cfg.disturbance_start = 0.0          # the callable decides when it acts
    delayed = []
    t_prev = None
    tau = np.zeros((n, nj))
    for k in range(steps + 1):
        t_ns = k * dt_ns
        t = t_ns * 1e-9
        if disturbance is not None:
            cfg.disturbance = np.asarray(disturbance(t), dtype=float)
        q, dq = arm.measure()
        if delay_steps > 0:
            delayed.append((q, dq, t_ns))
            q, dq, t_meas = delayed.pop(0) if len(delayed) > delay_steps else delayed[0]
        else:
            t_meas = t_ns
        if drop_every > 0 and k > 0 and k % drop_every == 0:
            # a lost state: no control sample, the previous command stays held
            if k < steps:
                arm.advance(tau)
            for key in (log if record else ()):
                if key != 'shortfall':
                    log[key][k] = log[key][k - 1]
            if record:
                log['shortfall'][k] = 0.0
            log_flags['violation'][k] = log_flags['violation'][k - 1]
            log_flags['saturated'][k] = log_flags['saturated'][k - 1]
            if track is not None:
                extra['track_x'][k] = extra['track_x'][k - 1]
                extra['track_x_ref'][k] = extra['track_x_ref'][k - 1]
            continue
        xd, dxd, ddxd = ref.sample(t_meas * 1e-9)
        dt = 0.0 if t_prev is None else (t_meas - t_prev) * 1e-9
        t_prev = t_meas
        xl = xd - center if shift else xd
        if timing:
            t0 = time.perf_counter()
            tau, d = ctrl.step(q, dq, xl, dxd, ddxd, dt)
            extra['step_seconds'][k] = time.perf_counter() - t0
        else:
            tau, d = ctrl.step(q, dq, xl, dxd, ddxd, dt)
        if shift:
            d = dataclasses.replace(d, x=d.x + center)
        x_true = kin.fk(arm.q)
        ratio = np.abs(x_true - center) / params.kc                 # the true position, at t_k
        acc.update(t, d.z, tau, ratio, d.shortfall, d.weight_norms,
                   np.any(np.abs(d.tau_unsaturated) > params.effort_limit, -1))
        if track is not None:
            extra['track_x'][k] = x_true[track]
            extra['track_x_ref'][k] = np.broadcast_to(xd, (n, 3))[track]
        if record:
            for key, val in (('x', d.x), ('x_ref', np.broadcast_to(xd, (n, 3))), ('z', d.z),
                             ('omega', d.omega), ('tau', tau), ('tau_x', d.tau_x),
                             ('weight_norms', d.weight_norms), ('p_hat', d.p_hat),
                             ('barrier_margin', d.barrier_margin), ('q', q), ('dq', dq),
                             ('shortfall', d.shortfall)):
                log[key][k] = val
        log_flags['violation'][k] = d.violation
        log_flags['saturated'][k] = d.saturated
        if k < steps:
            arm.advance(tau)
        if progress is not None and (k % 500 == 0 or k == steps):
            progress(t)
    log.update(log_flags)
    if freeze_diverged:
        extra['diverged'] = arm.diverged.copy()
        extra['diverged_at'] = arm.diverged_at.copy()
    log['summary'] = acc.finalise(**extra)
    if keep_weights:
        log['final_weights'] = {'W': ctrl.state.W.copy(), 'p_hat': ctrl.state.p_hat.copy()}
    log['t'] = np.arange(steps + 1) * dt_ns * 1e-9
    log['kc'] = params.kc
    log['box_center'] = center
    return log


ENGINES = ('auto', 'numpy', 'c', 'numba')   # numba: the removed engine's name, runs C


def choose_engine(sc: Scenario, engine: str = 'auto') -> tuple[str, str]:
    """(engine, why): the engine that runs ``sc`` for ``engine``. 'auto' is the compiled C
    engine where it supports the scenario and can be built or loaded here, else numpy, and
    ``why`` says which and why (printed by ``simulate``)."""
    if engine not in ENGINES:
        raise ValueError(f'engine must be one of {list(ENGINES)}, got {engine!r}')
    if engine == 'numpy':
        return 'numpy', 'numpy (the reference), as asked'
    if engine == 'numba':
        return 'c', 'c (the compiled engine; --engine numba is the removed engine\'s name)'
    if engine == 'c':
        return 'c', 'c (the compiled engine), as asked'
    from .engine import batch, clib
    why = batch.unsupported(sc)
    if why is not None:
        return 'numpy', f'numpy, because {why}'
    if not batch.available('c'):
        cc = clib.compiler()
        looked = ("'cc' or 'gcc' on PATH" if cc == 'cc' else
                  f"${'IBNLF_CC' if os.environ.get('IBNLF_CC') else 'CC'}={cc!r}")
        return 'numpy', (f'numpy, because the C engine is not built and no C compiler was '
                         f'found ({looked})')
    try:                # build (or load) it now: a failed build falls back, as promised
        clib.library()
    except (clib.CompileError, clib.CompilerNotFoundError, clib.LayoutError, OSError) as exc:
        return 'numpy', f'numpy, because the C engine could not be built or loaded: {exc}'
    return 'c', 'c (the compiled engine; --engine numpy runs the numpy reference)'


def simulate(sc: Scenario, progress=None, engine: str = 'numpy', weights=None,
             keep_weights: bool = False) -> dict:
    """One closed loop; arrays (K, 3). ``engine``: 'numpy' (the reference), 'c' (the same
    loop compiled: ``ibnlf_ros.offline.engine``; iblf on the RRP arm, 'numba' is an alias)
    or 'auto' (``choose_engine``). ``weights`` = (W (3, l), p_hat (3,)): start from them (a
    warm start); ``keep_weights``: the final ones in ``run['final_weights']`` = {'W': (3, l),
    'p_hat': (3,)}. Both engines take them."""
    engine = choose_engine(sc, engine)[0]
    if engine == 'c':
        log = _simulate_compiled(sc, progress, weights, keep_weights)
    else:
        log = simulate_batch(sc, progress=progress, initial_weights=weights,
                             keep_weights=keep_weights)
    run = {k: (v[:, 0] if isinstance(v, np.ndarray) and v.ndim >= 2
               and k not in ('kc', 'box_center') else v)
           for k, v in log.items()}
    if keep_weights:
        run['final_weights'] = {k: v[0] for k, v in log['final_weights'].items()}
    return run


def _simulate_compiled(sc: Scenario, progress, weights, keep_weights: bool) -> dict:
    """``simulate_batch_fast`` for one run, starting from ``weights`` and keeping the final
    ones: the engine's state (``batch.prepare``) holds W and p_hat, set before the run."""
    from .engine import batch
    if weights is None and not keep_weights:
        return batch.simulate_batch_fast(sc, progress=progress, engine='c')
    st = batch.prepare(sc)
    if weights is not None:
        W, p_hat = (np.asarray(v, dtype=float) for v in weights)
        if W.shape != st.W.shape[1:] or p_hat.shape != st.p_hat.shape[1:]:
            raise ValueError(f'weights of shape W {W.shape}, p_hat {p_hat.shape}; the '
                             f'compiled engine runs W {st.W.shape[1:]}, p_hat '
                             f'{st.p_hat.shape[1:]}')
        st.W[...] = W
        st.p_hat[...] = p_hat
    log = batch.finish(st, batch.run(st, batch.kernel('c'), progress))
    if keep_weights:
        log['final_weights'] = {'W': st.W.copy(), 'p_hat': st.p_hat.copy()}
    return log


def scenario_weights_identity(sc: Scenario, law: str = 'iblf') -> dict:
    """What the weights of ``sc``'s controller running ``law`` belong to (the identity of
    ``ibnlf_ros.core.weights``, as the controller node computes it)."""
    from ibnlf_ros.params.controller import weights_identity
    return weights_identity(sc.controller, sc.kinematics, law, sc.controller_params)


def metrics_of(sc: Scenario, run: dict, window: float = 4.0) -> dict:
    sf = run['shortfall']
    return compute_metrics(run['t'], run['x'], run['x_ref'], run['tau'], run['weight_norms'],
                           run['kc'], scenario=sc.name, window=window,
                           center=run.get('box_center'),
                           extra={'push_back_samples': int(np.count_nonzero(run['violation'])),
                                  'saturated_samples': int(np.count_nonzero(run['saturated'])),
                                  'peak_shortfall': np.max(sf, axis=0).tolist(),
                                  'shortfall_samples': int(np.count_nonzero(np.any(sf > 0, 1))),
                                  'source': 'simulate'})


def left_the_box_report(m: dict, run: dict) -> str:
    """The banner ``simulate`` prints when the run violated the box (exit status 4)."""
    c = run.get('box_center', 0.0)
    bad = np.flatnonzero(np.any(np.abs(run['x'] - c) >= run['kc'], axis=1))
    first = float(run['t'][bad[0]]) if bad.size else float('nan')
    sf = ', '.join(f'{v:.1f}' for v in m['peak_shortfall'])
    ratio = ', '.join(f'{v:.3f}' for v in m['max_abs_x_over_kc'])
    short = np.flatnonzero(np.any(run['shortfall'] > 0.0, axis=1))
    cause = ('the actuators could not hold it: the barrier and brake asked for up to '
             f'[{sf}] [N m, N m, N] more than effort_limit, in {short.size} samples from '
             f't = {float(run["t"][short[0]]):.3f} s'
             if short.size else 'no effort shortfall: the limits were not the cause')
    return ('*' * 78 + '\n'
            f'LEFT THE BOX: {m["violations"]} samples with |x_i| >= kc_i, the first at t = '
            f'{first:.3f} s; max |x|/kc = [{ratio}]\n{cause}\n' + '*' * 78)


def write_report(out: Path, sc: Scenario, run: dict, metrics: dict,
                 figure: bool = True) -> None:
    out.mkdir(parents=True, exist_ok=True)
    write_metrics(out / 'metrics.json', metrics)
    if figure:
        write_figure(out / 'figure.png', [dict(run, label=sc.name)],
                     title=f'{sc.name}: {sc.duration:g} s (offline simulation)')
    # stored, not deflated: the series are noisy doubles that deflate by a fifth, for more
    # time than the compiled run itself takes (0.1 s of a 10 s paper run)
    np.savez(out / 'run.npz', **{k: v for k, v in run.items() if isinstance(v, np.ndarray)})


def _build_errors(engine: str) -> tuple:
    if engine != 'c':
        return ()
    from .engine.clib import CompileError, CompilerNotFoundError
    return (CompileError, CompilerNotFoundError)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog='simulate', description=__doc__.split('\n\n')[0])
    ap.add_argument('scenario', help='paper, tuned, or a path to a scenario YAML')
    ap.add_argument('--out', required=True, type=Path, help='output directory')
    ap.add_argument('--duration', type=float, default=None, help='override the duration [s]')
    ap.add_argument('--window', type=float, default=4.0, help='late window [s] (default 4)')
    ap.add_argument('--no-figure', action='store_true', help='skip figure.png')
    ap.add_argument('--engine', choices=ENGINES, default='auto',
                    help='auto (default: the compiled C engine where it supports the '
                         'scenario, else numpy; it says which ran), numpy (the reference) or '
                         'c (iblf on the RRP arm; numba is an alias of c)')
    ap.add_argument('--weights-in', type=Path, default=None, metavar='FILE',
                    help='start from the weights in FILE (saved by --weights-out or the '
                         'node\'s ~/save_weights; default: the scenario\'s weights_file, if '
                         'any); a file of another basis, law, joints or model is refused')
    ap.add_argument('--weights-out', type=Path, default=None, metavar='FILE',
                    help='save the final W_hat and p_hat to FILE (.npz)')
    a = ap.parse_args(argv)
    try:
        sc = load_scenario(a.scenario, a.duration)
    except ScenarioError as exc:
        print(f'simulate: {exc}', file=sys.stderr)
        return 2
    print(f'simulate: scenario {sc.name} ({sc.path}), {sc.duration:g} s', file=sys.stderr)
    weights_in = a.weights_in
    if weights_in is None and sc.controller.get('weights_file'):
        weights_in = Path(sc.controller['weights_file']).expanduser()
    weights = None
    identity = scenario_weights_identity(sc) if weights_in or a.weights_out else None
    if weights_in is not None:
        try:
            saved = read_weights(weights_in, identity)
        except WeightsFileError as exc:
            print(f'simulate: {exc}', file=sys.stderr)
            return 2
        weights = (saved.W, saved.p_hat)
        print(f'simulate: starting from the weights in {weights_in} (|W_hat| per axis '
              f'{np.linalg.norm(saved.W, axis=1).round(4).tolist()})', file=sys.stderr)
    engine, why = choose_engine(sc, a.engine)
    if a.engine in ('c', 'numba'):
        from .engine.batch import unsupported
        why_not = unsupported(sc)
        if why_not is not None:            # refused before claiming it runs
            print(f'simulate: --engine {a.engine}: {why_not}; --engine numpy (or auto) runs '
                  f'this scenario', file=sys.stderr)
            return 2
    print(f'simulate: engine {why}', file=sys.stderr)
    t0 = time.perf_counter()
    try:
        run = simulate(sc, progress=sim_time_printer(sys.stderr, sc.duration),
                       engine=engine, weights=weights, keep_weights=a.weights_out is not None)
    except RuntimeError as exc:         # NotImplementedError, or no C compiler
        if not isinstance(exc, (NotImplementedError, *_build_errors(engine))):
            raise
        print(f'simulate: --engine {a.engine}: {exc}', file=sys.stderr)
        return 2
    wall = time.perf_counter() - t0
    m = metrics_of(sc, run, a.window)
    m['wall_time'] = wall
    m['engine'] = engine
    write_report(a.out, sc, run, m, figure=not a.no_figure)
    if a.weights_out is not None:
        fw = run['final_weights']
        write_weights(a.weights_out, fw['W'], fw['p_hat'], identity, info={
            'source': 'simulate', 'scenario': sc.name, 'scenario_path': str(sc.path),
            'duration': sc.duration, 'engine': engine,
            'weights_in': None if weights_in is None else str(weights_in),
            'saved_at': time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())})
        print(f'simulate: wrote the final weights to {a.weights_out}', file=sys.stderr)
    print(format_table(m))
    fig = '' if a.no_figure else f' and {a.out / "figure.png"}'
    print(f'wrote {a.out / "metrics.json"}{fig} ({wall:.1f} s wall)')
    if m['violations'] > 0:
        banner = left_the_box_report(m, run)
        print(banner)
        print(banner, file=sys.stderr)
        return EXIT_LEFT_THE_BOX
    return 0


if __name__ == '__main__':
    sys.exit(main())
