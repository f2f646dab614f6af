"""The offline closed loop compiled: the iBLF step and the RK4 plant, per robot, in C.

``simulate_batch_fast`` runs what ``ibnlf_ros.offline.simulate.simulate_batch`` runs for
``law='iblf'`` on the RRP arm, with the same arguments and the same log and summary,
compiled: one loop per robot over the samples, no per-sample Python. The kernels are in
``engine.c`` (beside this file), mirrored from the numpy path expression by expression (same
expressions, same order, so they agree to rounding); ``clib`` builds and loads them with
ctypes, and splits the robots over threads.

This module holds the packing of a run (``prepare``): the constants into the named records
of ``clib`` (``IblfParams`` for the controller, ``PlantParams`` for the arm, ``RbfLayout`` for
an RBF network or ``StructuredLayout`` for the structured basis, each the ctypes mirror of the
C struct of that name, filled by field name from ``RBFNetwork.layout()`` or
``StructuredBasis.layout()``) and
the state into arrays; the noise drawn in numpy from the plant's generator, in blocks, in the
order the numpy path draws it (``run``); and the log and summary of ``simulate_batch``
(``finish``; the summary through ``RunSummary.from_engine``, the same keys as the numpy
path's accumulator). The numpy path stays the readable reference;
``test/integration/test_c_engine.py`` holds the engine to 1e-9 on the ``paper``, ``tuned``,
``general`` and ``general-lattice`` scenarios and on runs where the safety filter of
``saturation`` acts.

What is compiled, each beside the reference it mirrors:

- ``axis`` = ``iblf.axis_terms`` on floats (``_pieces``, ``_T``, ``_rho_bar_partials_from``);
- ``step`` = ``IblfController.step`` for one robot, including the barrier-first allocation,
  the brakes, the tracking yield and the push-back of ``saturation``, with any of three bases
  (``nn.basis`` rbf: ``RBFNetwork``; structured: ``StructuredBasis``, ``general-lattice``;
  regressor_shared: ``RegressorBasis`` with one theta, the ``general`` preset);
- ``accel`` / the RK4 loop = ``RRPDynamics._accel`` and ``integrator.rk4_hold``.

Supported: the RRP arm and the iBLF law (the baselines run on the numpy path), any reference
(sampled in numpy beforehand), measurement noise, a constant disturbance from
``disturbance_start`` or the per-run step disturbances of the ``safety`` and ``study``
draws. Not supported (``NotImplementedError`` naming it): lost states, delays, a payload step.

There was a numba engine of the same kernels until 2026-12; C beat it on every measured
figure (docs/performance.md) and loads in milliseconds, so it was removed. ``engine='numba'``
is still accepted and runs the C engine.
"""

from __future__ import annotations

import time
from types import SimpleNamespace

import numpy as np

from ibnlf_ros.core.kinematics import make_kinematics
from sim_plant.config import PlantConfig
from sim_plant.dynamics import PlantDivergedError, RRPDynamics

from ..summary import RunSummary
from .one import layer, params_record

__all__ = ['available', 'simulate_batch_fast', 'prepare', 'run', 'finish', 'unsupported',
           'factor_centres', 'engine_name', 'BLOCK', 'ENGINES', 'ALIASES']

BLOCK = 500           # samples per compiled call (noise drawn and progress shown per block)
ENGINES = ('c',)
ALIASES = {'numba': 'c'}          # the numba engine was removed; its name runs the C engine


def engine_name(engine: str) -> str:
    """The compiled engine that ``engine`` names (``ENGINES``, or an alias of one)."""
    name = ALIASES.get(engine, engine)
    if name not in ENGINES:
        raise ValueError(f'engine must be one of {list(ENGINES) + list(ALIASES)}, got '
                         f'{engine!r}')
    return name


def available(engine: str = 'c') -> bool:
    """Whether ``engine`` can run here: its library is built, or a C compiler is there to
    build it."""
    engine_name(engine)
    from . import clib
    return clib.available()


def factor_centres(ck: np.ndarray, kidx: np.ndarray):
    """The centres as distinct values per input: (use, idx (l, M), values (M, V), counts (M,)).

    ``use`` when that needs fewer exps per sample than one per node (grid and literal layouts).
    """
    nodes = ck.shape[0]
    cols = [np.unique(ck[:, m], return_inverse=True) for m in kidx]
    counts = np.array([c[0].size for c in cols], dtype=np.int64)
    width = int(counts.max()) if counts.size else 1
    vals = np.zeros((max(len(cols), 1), width))
    idx = np.zeros((nodes, max(len(cols), 1)), dtype=np.int64)
    for mm, (u, inv) in enumerate(cols):
        vals[mm, :u.size] = u
        idx[:, mm] = inv.ravel()
    use = bool(len(cols) > 0 and int(counts.sum()) < nodes)
    return use, idx, vals, (counts if counts.size else np.ones(1, dtype=np.int64))


def unsupported(sc, law: str = 'iblf') -> str | None:
    """Why the compiled engine cannot run scenario ``sc`` with ``law``, or None if it can."""
    if law != 'iblf':
        return f'the compiled engine runs law iblf only, got {law!r}'
    if sc.controller['robot'] != 'rrp':
        return f'the compiled engine is RRP only, got robot {sc.controller["robot"]!r}'
    if PlantConfig(sc.plant).payload_step_time >= 0.0:
        return 'the compiled engine has no payload step'
    if sc.controller_params.nn.basis in ('regressor', 'regressor_axes'):
        return (f'the compiled engine has no nn.basis '
                f'{sc.controller_params.nn.basis} (numpy only; of the regressor bases it '
                f'runs regressor_shared)')
    center = sc.controller_params.box_center
    if np.any(center != 0.0):
        return (f'the compiled engine knows only a box centred at the origin, got '
                f'box_center {center.tolist()}')
    return None


def prepare(sc, q0=None, dq0=None, payloads=None, batch=None, record: bool = True,
            disturbance=None, drop_every: int = 0, delay_steps: int = 0, law: str = 'iblf',
            track: int | None = None, step_disturbance=None) -> SimpleNamespace:
    """Check what is supported and pack what the kernels read and write (the state of the
    run: ``run`` advances it, ``finish`` turns it into the log): the constants as the records
    ``params`` (``clib.IblfParams``), ``plant`` (``clib.PlantParams``) and the network:
    ``net`` (``clib.RbfLayout``, pointing into arrays the record keeps alive) for nn.basis
    rbf, or ``lattice`` (``clib.StructuredLayout``) for nn.basis structured, the other None
    (both None for regressor_shared, whose scales are in ``params``); the state and the
    outputs as arrays."""
    from . import clib
    if drop_every or delay_steps:
        raise NotImplementedError('the compiled engine has no lost states or delays')
    if disturbance is not None:
        raise NotImplementedError('the compiled engine takes step_disturbance=(d, t_on, '
                                  't_off), not a callable')
    why = unsupported(sc, law)
    if why is not None:
        raise NotImplementedError(why)
    cfg = PlantConfig(sc.plant)
    p = sc.controller_params
    if q0 is None:
        q0s, dq0s = cfg.initial_state()
        n = batch or 1
        q0, dq0 = np.tile(q0s, (n, 1)), np.tile(dq0s, (n, 1))
    q = np.array(np.atleast_2d(q0), dtype=float, order='C')
    n = q.shape[0]
    dq = (np.zeros_like(q) if dq0 is None
          else np.array(np.atleast_2d(dq0), dtype=float, order='C'))
    if q.shape != (n, 3) or dq.shape != q.shape:
        raise ValueError(f'q0 and dq0 must both be (N, 3), got {q.shape} and {dq.shape}')
    dyn = RRPDynamics(cfg.dynamics, None if payloads is None else np.asarray(payloads, float))
    m3s = np.broadcast_to(np.asarray(dyn.m3, dtype=float), (n,)).copy()
    plant = clib.PlantParams.of(m2=dyn.m2, I1=dyn.I1, I2=dyn.I2, l1=dyn.l1, fv=dyn.fv,
                                fc=dyn.fc, eps=dyn.eps, g=dyn.g, dt=cfg.dt,
                                effort_limit=cfg.effort_limit, substeps=int(cfg.substeps))
    kin = make_kinematics(sc.controller['robot'])
    if kin.l1 != dyn.l1:
        raise NotImplementedError(f'the compiled engine assumes the plant l1 ({dyn.l1}) of the '
                                  f'controller ({kin.l1})')
    # the NN's records (one.layer: the node's hot path packs the same); S_prev holds the
    # previous sample's S (rbf; the three S_i of regressor_shared) or the factors S is rebuilt
    # from (structured)
    net, lattice, nodes, s_row, _, _, scale = layer(p, kin)
    params = params_record(p, kin, scale)     # the controller's record, as the node's
    ref = sc.make_reference()
    dt_ns = int(round(cfg.dt * 1e9))
    steps = int(round(sc.duration / cfg.dt))
    tk = np.arange(steps + 1) * dt_ns * 1e-9
    # the numpy path samples at t_meas * 1e-9, t_meas = k dt_ns: all samples at once
    t_ref = (np.arange(steps + 1) * dt_ns) * 1e-9
    try:
        refs = np.ascontiguousarray(np.stack(ref.sample(t_ref), axis=1))
    except (ValueError, TypeError):
        refs = None
    if refs is None or refs.shape != (steps + 1, 3, 3):      # a reference of scalars only
        refs = np.empty((steps + 1, 3, 3))
        for k in range(steps + 1):
            refs[k] = np.stack(ref.sample(t_ref[k]))
    if step_disturbance is not None:
        d, t_on, t_off = (np.asarray(v, dtype=float) for v in step_disturbance)
        d = np.broadcast_to(d, (n, 3)).copy()
        t_on = np.broadcast_to(t_on, (n,)).copy()
        t_off = np.broadcast_to(t_off, (n,)).copy()
        dist_start = 0.0
    else:
        d = np.tile(cfg.disturbance, (n, 1))
        t_on, t_off = np.full(n, -np.inf), np.full(n, np.inf)
        dist_start = cfg.disturbance_start
    kk = steps + 1 if record else 1
    return SimpleNamespace(
        cfg=cfg, p=p, n=n, nodes=nodes, steps=steps, dt_ns=dt_ns, tk=tk, record=bool(record),
        track=track, q=q, dq=dq, tau=np.zeros((n, 3)),
        W=np.full((n, 3, nodes), float(p.weight_initial)),
        p_hat=np.tile(p.p_hat_initial, (n, 1)), S_prev=np.zeros((n, s_row)),
        om_prev=np.zeros((n, 3)), dp_prev=np.zeros((n, 3)), active=np.zeros(n, dtype=np.bool_),
        m3s=m3s, params=params, plant=plant, net=net, lattice=lattice, refs=refs, d=d,
        t_on=t_on,
        t_off=t_off, dist_start=float(dist_start), late_from=sc.duration - 4.0,
        sums=np.zeros((2, n, 3)),
        peaks=np.zeros((6, n, 3)), counts=np.zeros((2, n), dtype=np.int64),
        rec=np.empty((12, kk, n, 3)), rec_flags=np.zeros((2, kk, n), dtype=np.bool_),
        track_out=np.zeros((2, steps + 1, 3)), status=np.zeros(n, dtype=np.int64))


def kernel(engine: str = 'c'):
    """The block function of ``engine``: f(state, k0, samples, noise_q, noise_v)."""
    engine_name(engine)
    from .clib import block
    return block


def run(st: SimpleNamespace, block, progress=None, timing: bool = False,
        freeze_diverged: bool = False):
    """Advance the prepared run ``st`` over all its samples with ``block`` (``kernel``),
    BLOCK samples per call; returns the wall time per sample of each block when ``timing``.
    A run whose plant diverges raises, or with ``freeze_diverged`` is left where it was (the
    kernels skip it from then on) and flagged by ``finish``."""
    cfg, n, steps = st.cfg, st.n, st.steps
    sq, sv = cfg.noise
    # the plant's generator (numpy.random is imported only for a run that has noise)
    rng = np.random.default_rng(cfg.noise_seed) if sq > 0.0 or sv > 0.0 else None
    step_seconds = np.zeros(steps + 1) if timing else None
    for k0 in range(0, steps + 1, BLOCK):
        nb = min(BLOCK, steps + 1 - k0)
        # noise as the numpy path draws it: per sample q (if any), then dq (if any)
        nq = np.zeros((nb, n, 3))
        nv = np.zeros((nb, n, 3))
        if sq > 0.0 or sv > 0.0:
            for kk in range(nb):
                if sq > 0.0:
                    nq[kk] = rng.normal(0.0, sq, (n, 3))
                if sv > 0.0:
                    nv[kk] = rng.normal(0.0, sv, (n, 3))
        t0 = time.perf_counter()
        block(st, k0, nb, nq, nv)
        if timing:
            step_seconds[k0:k0 + nb] = (time.perf_counter() - t0) / nb
        if np.any(st.status) and not freeze_diverged:
            i = int(np.flatnonzero(st.status)[0])
            raise PlantDivergedError(
                f'plant state diverged at t = {st.status[i] * cfg.dt:.6f} s (run {i}): q = '
                f'{st.q[i].tolist()}, dq = {st.dq[i].tolist()}; expected finite |q| <= 1000 '
                f'and |dq| <= 10000')
        if progress is not None:
            progress(st.tk[k0 + nb - 1])
    return step_seconds


def finish(st: SimpleNamespace, step_seconds=None, freeze_diverged: bool = False) -> dict:
    """The log and summary of ``simulate_batch`` from a run ``run`` has advanced."""
    extra = {}
    if st.track is not None:
        extra['track_x'] = st.track_out[0]
        extra['track_x_ref'] = st.track_out[1]
    if step_seconds is not None:
        extra['step_seconds'] = step_seconds
    if freeze_diverged:            # as simulate_batch(freeze_diverged=True): which and when
        extra['diverged'] = st.status != 0
        extra['diverged_at'] = np.where(st.status != 0, st.status * st.cfg.dt, np.nan)
    summary = RunSummary.from_engine(st.sums, st.peaks, st.counts,
                                     late_samples=np.count_nonzero(st.tk >= st.late_from),
                                     samples=st.steps + 1).finalise(**extra)
    log = {}
    if st.record:
        keys = ('x', 'x_ref', 'z', 'omega', 'tau', 'tau_x', 'weight_norms', 'p_hat',
                'barrier_margin', 'q', 'dq', 'shortfall')
        log = {k: st.rec[j] for j, k in enumerate(keys)}
        log['violation'] = st.rec_flags[0]
        log['saturated'] = st.rec_flags[1]
    log['summary'] = summary
    log['t'] = st.tk
    log['kc'] = st.p.kc
    log['box_center'] = st.p.box_center
    return log


def simulate_batch_fast(sc, q0=None, dq0=None, payloads=None, batch=None, progress=None,
                        record: bool = True, disturbance=None, drop_every: int = 0,
                        delay_steps: int = 0, law: str = 'iblf', track: int | None = None,
                        timing: bool = False, step_disturbance=None,
                        engine: str = 'c', freeze_diverged: bool = False) -> dict:
    """``simulate_batch`` compiled (see the module docstring for what is supported).

    ``step_disturbance`` = (d (N, 3), t_on (N,), t_off (N,)) is the per-run disturbance of
    the safety and study draws (d while t_on <= t < t_off); a general callable
    ``disturbance`` is not supported here. ``engine``: 'c' (``ENGINES``; 'numba' is an alias).
    ``freeze_diverged``: a diverging run is skipped from then on and flagged in
    ``summary['diverged']`` / ``['diverged_at']`` instead of raising (its summary stops
    there; the numpy path holds it at its last plausible state and goes on counting).
    """
    block = kernel(engine)
    st = prepare(sc, q0, dq0, payloads, batch, record, disturbance, drop_every, delay_steps,
                 law, track, step_disturbance)
    return finish(st, run(st, block, progress, timing, freeze_diverged), freeze_diverged)
