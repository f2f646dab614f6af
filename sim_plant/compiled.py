"""The plant node's side of ``hot_path: compiled`` (``plant_rt.c`` beside this file, which
#includes the offline C engine's ``engine.c``: the same RRP arm, the same RK4).

In compiled mode the node creates no Python publisher of /joint_states, /clock or
~/end_effector and no Python command subscription: a C thread on the node's own rcl handle
owns them and runs the lockstep answer-and-step loop, or the realtime 1/dt tick, without the
interpreter. Python keeps the parameters, the start check (matched counts read from the C
entities), the 1 Hz diagnostics, the log lines (events the thread leaves in a ring) and the
summary (its counters). The library is built by ``ibnlf_ros/nodes/rt_build.py``, as the
controller's: with the package (``libibnlf_plant.so`` and its key file), else on first use
into the C engine's cache.

Not covered (``unsupported``; hot_path compiled refuses, auto falls back to python): model
urdf (Pinocchio), and measurement noise > 0 (numpy's random stream is not reproduced in C).
"""

from __future__ import annotations

import ctypes
from pathlib import Path

import numpy as np

from ibnlf_ros.nodes import rt_build
from ibnlf_ros.offline.engine import clib

from .dynamics import RRPDynamics

__all__ = ['PlantUnavailable', 'CompiledPlant', 'PlantSpec', 'PlantEvent', 'library', 'choose',
           'unsupported', 'spec_of', 'build_packaged', 'STATS', 'S_IDLE', 'S_RUNNING',
           'S_DONE', 'S_DIVERGED', 'S_FAILED', 'S_STOPPED', 'E_BAD', 'E_TIMEOUT',
           'E_PUBLISH_WAIT', 'TOPICS']

SOURCE = Path(__file__).with_name('plant_rt.c')
PACKAGED = Path(__file__).with_name(rt_build.PLANT_PACKAGED_NAME)

# the summary's counters, in plant_rt.c's order (C_STEPS ...); publish_wait_s is C_PUBLISH_WAIT_NS
STATS = ('steps', 'bad_commands', 'stale_answers', 'fault_commands', 'foreign_commands',
         'missing', 'late', 'timeouts', 'resent_states', 'dropped_states', 'dropped_commands',
         'publish_waits')
C_PUBLISH_WAIT_NS, C_K, C_STATUS, C_EVENTS_DROPPED, C_PERIODS_DROPPED, C_ERRORS, C_TAKEN, \
    C_PUBLISHED = range(12, 20)
S_IDLE, S_RUNNING, S_DONE, S_DIVERGED, S_FAILED, S_STOPPED = range(6)
E_BAD, E_TIMEOUT, E_PUBLISH_WAIT = 1, 2, 3
TOPICS = ('/joint_states', '/clock', '~/end_effector')

_D = ctypes.c_double
_I64 = ctypes.c_int64
_P = ctypes.c_void_p


class PlantUnavailable(RuntimeError):
    """The compiled plant cannot be built, loaded or run here; the text says why."""


class PlantSpec(ctypes.Structure):
    _fields_ = [('pl', clib.PlantParams), ('m3', _D), ('m3_step', _D), ('disturbance', _D * 3),
                ('disturbance_start', _D), ('payload_step_time', _D), ('q0', _D * 3),
                ('dq0', _D * 3), ('command_timeout', _D), ('state_delay', _D),
                ('end_step', _I64), ('realtime', _I64), ('drop_state_every', _I64),
                ('drop_command_every', _I64)]


class PlantEvent(ctypes.Structure):
    _fields_ = [('kind', _I64), ('k', _I64), ('n', _I64), ('topic', _I64), ('v', _D * 16)]


def unsupported(cfg) -> str | None:
    """Why the compiled plant cannot run ``cfg`` (a PlantConfig), or None."""
    if cfg.model != 'rrp':
        return f'the compiled plant runs the RRP arm only (model rrp), got model {cfg.model!r}'
    if cfg.n != 3:
        return f'the compiled plant runs 3 joints, got {cfg.n}'
    if not cfg.dt * 1e9 < 2.0**62:
        return f'the compiled plant keeps time in int64 nanoseconds, got dt {cfg.dt!r} s'
    if cfg.noise[0] > 0.0 or cfg.noise[1] > 0.0:
        return (f'the compiled plant has no measurement noise (numpy\'s random stream is not '
                f'reproduced in C), got noise_position_std {cfg.noise[0]!r} and '
                f'noise_velocity_std {cfg.noise[1]!r}; expected both 0')
    return None


def choose(cfg, asked: str) -> tuple[str, str]:
    """('compiled' or 'python', why) for the plant parameter ``hot_path``; ('error', why)
    when compiled was asked for and cannot run here."""
    if asked == 'python':
        return 'python', 'hot_path python'
    why = unsupported(cfg)
    if why is None:
        try:
            library()
        except (PlantUnavailable, OSError) as exc:
            why = str(exc)
    if why is None:
        return 'compiled', 'hot_path compiled'
    return ('python' if asked == 'auto' else 'error'), why


def build_packaged(dest: Path) -> Path:
    return rt_build.build_packaged(dest, clib.SOURCE, SOURCE, rt_build.PLANT_PACKAGED_NAME,
                                   rt_build.PLANT_LIBS)


_LIB = None


def library() -> ctypes.CDLL:
    """The loaded plant library (built first when this source has none)."""
    global _LIB
    if _LIB is not None:
        return _LIB
    try:
        path = rt_build.library_path(clib.SOURCE, SOURCE, PACKAGED, clib.cache_dir(),
                                     'ibnlf-plant', rt_build.PLANT_LIBS)
    except rt_build.BuildError as exc:
        raise PlantUnavailable(str(exc).replace('hot_path compiled', 'the compiled plant')
                               .replace('hot_path python', 'plant hot_path python')) from None
    try:
        lib = ctypes.CDLL(str(path))
    except OSError as exc:
        raise PlantUnavailable(f'the compiled plant library {path} does not load: {exc}') \
            from None
    _declare(lib)
    sizes = [int(lib.ibnlf_plant_sizes(i)) for i in range(5)]
    ours = [ctypes.sizeof(PlantSpec), ctypes.sizeof(PlantEvent), PlantSpec.m3.offset,
            PlantSpec.drop_command_every.offset, 20]
    if sizes != ours:
        raise PlantUnavailable(f'the compiled plant library {path} lays out its records as '
                               f'{sizes}, compiled.py as {ours}: expected them equal')
    clib._declare(lib)
    bad = clib.layout_mismatches(clib.PlantParams, lib)
    if bad:
        raise PlantUnavailable('; '.join(bad))
    _LIB = lib
    return lib


def _declare(lib) -> None:
    for name, res, args in (
            ('ibnlf_plant_sizes', ctypes.c_size_t, [_I64]),
            ('ibnlf_plant_create', _P, [_P, _P, ctypes.POINTER(PlantSpec),
                                        ctypes.POINTER(ctypes.c_char_p), ctypes.c_char_p,
                                        ctypes.c_char_p, ctypes.c_size_t]),
            ('ibnlf_plant_start', ctypes.c_int, [_P]),
            ('ibnlf_plant_begin', None, [_P]),
            ('ibnlf_plant_counter', _I64, [_P, _I64]),
            ('ibnlf_plant_count', _I64, [_P, _I64]),
            ('ibnlf_plant_events', _I64, [_P, _P, _I64]),
            ('ibnlf_plant_periods', _I64, [_P, _P, _I64]),
            ('ibnlf_plant_diverged', None, [_P, _P]),
            ('ibnlf_plant_wait_acked', ctypes.c_int, [_P, _I64, _D]),
            ('ibnlf_plant_stop', None, [_P]),
            ('ibnlf_plant_destroy', None, [_P]),
            ('ibnlf_plant_error', ctypes.c_char_p, [_P]),
            ('ibnlf_plant_steps', _I64, [ctypes.POINTER(PlantSpec), _I64, _P, _P, _P, _P, _P]),
            ('ibnlf_plant_classify', ctypes.c_int, [ctypes.c_char_p, _P])):
        f = getattr(lib, name)
        f.restype = res
        f.argtypes = args


def spec_of(cfg, q0=None, dq0=None) -> PlantSpec:
    """The run's constants of a PlantConfig (rrp), as SimulatedArm would integrate them."""
    dyn = RRPDynamics(cfg.dynamics)
    stepped = cfg.make_dynamics(cfg.payload_step_mass)
    if q0 is None:
        q0, dq0 = cfg.initial_state()
    pl = clib.PlantParams.of(m2=dyn.m2, I1=dyn.I1, I2=dyn.I2, l1=dyn.l1, fv=dyn.fv, fc=dyn.fc,
                             eps=dyn.eps, g=dyn.g, dt=cfg.dt, effort_limit=cfg.effort_limit,
                             substeps=int(cfg.substeps))
    # beyond 2**62 samples a run never ends either way (and int64 holds it)
    end = min(round(cfg.duration / cfg.dt), 2**62) if cfg.duration > 0 else -1
    return PlantSpec(pl=pl, m3=float(np.ravel(dyn.m3)[0]),
                     m3_step=float(np.ravel(stepped.m3)[0]),
                     disturbance=tuple(float(v) for v in cfg.disturbance),
                     disturbance_start=cfg.disturbance_start,
                     payload_step_time=cfg.payload_step_time,
                     q0=tuple(float(v) for v in np.ravel(q0)),
                     dq0=tuple(float(v) for v in np.ravel(dq0)),
                     command_timeout=cfg.command_timeout, state_delay=cfg.state_delay,
                     end_step=int(end), realtime=int(cfg.mode == 'realtime'),
                     drop_state_every=int(cfg.drop_state_every),
                     drop_command_every=int(cfg.drop_command_every))


def steps(cfg, cmds, q0=None, dq0=None):
    """The C arm over the commands ``cmds`` (n, 3) from the configured (or given) initial
    state, without rcl: (q (m + 1, 3), dq, applied (m, 3), stamps (m + 1,)), m = n or the
    sample whose state diverged. For the tests."""
    lib = library()
    cmds = np.ascontiguousarray(cmds, dtype=float).reshape(-1, 3)
    n = cmds.shape[0]
    q, dq = np.zeros((n + 1, 3)), np.zeros((n + 1, 3))
    applied, stamps = np.zeros((n, 3)), np.zeros(n + 1, dtype=np.int64)
    spec = spec_of(cfg, q0, dq0)
    m = int(lib.ibnlf_plant_steps(ctypes.byref(spec), n, cmds.ctypes.data, q.ctypes.data,
                                  dq.ctypes.data, applied.ctypes.data, stamps.ctypes.data))
    return q[:m + 1], dq[:m + 1], applied[:m], stamps[:m + 1]


def classify(label: str) -> tuple[int, int, bool]:
    """(1 fault / 2 stamped / 0 foreign, the stamp, beyond int64) of a label, as the C
    thread reads it. For the tests."""
    out = (ctypes.c_int64 * 2)()
    kind = int(library().ibnlf_plant_classify(label.encode(), ctypes.addressof(out)))
    return kind, int(out[0]), bool(out[1])


class CompiledPlant:
    """One C thread serving the plant's commands and states on ``node`` (see plant_rt.c).
    Everything here runs in Python threads and never waits for a sample except
    ``wait_acked``."""

    def __init__(self, node, cfg, q0, dq0, frame_id: str) -> None:
        self.lib = library()
        err = ctypes.create_string_buffer(1100)
        names = (ctypes.c_char_p * 3)(*[j.encode() for j in cfg.joints])
        self.spec = spec_of(cfg, q0, dq0)
        h = self.lib.ibnlf_plant_create(node.handle.pointer, node.context.handle.pointer,
                                        ctypes.byref(self.spec), names, frame_id.encode(), err,
                                        len(err))
        if not h:
            raise PlantUnavailable(f'the compiled plant could not create its rcl entities: '
                                   f'{err.value.decode(errors="replace")}')
        self.h = h
        self._events = (PlantEvent * 1024)()
        self._periods = np.zeros(65536, dtype=np.int64)
        if self.lib.ibnlf_plant_start(h) != 0:
            self.lib.ibnlf_plant_destroy(h)
            self.h = None
            raise PlantUnavailable('the compiled plant could not start its thread')

    def begin(self) -> None:
        """The start check passed: the thread publishes the first state."""
        self.lib.ibnlf_plant_begin(self.h)

    def counter(self, which: int) -> int:
        return int(self.lib.ibnlf_plant_counter(self.h, which))

    def stats(self) -> dict:
        d = {k: self.counter(i) for i, k in enumerate(STATS)}
        d['publish_wait_s'] = self.counter(C_PUBLISH_WAIT_NS) * 1e-9
        return d

    @property
    def step_index(self) -> int:
        return self.counter(C_K)

    @property
    def status(self) -> int:
        return self.counter(C_STATUS)

    def count(self, which: int) -> int:
        """Matched readers of TOPICS[which] (0..2); 3: matched writers of the commands."""
        return int(self.lib.ibnlf_plant_count(self.h, which))

    def events(self) -> list[PlantEvent]:
        n = int(self.lib.ibnlf_plant_events(self.h, ctypes.addressof(self._events), 1024))
        return [PlantEvent.from_buffer_copy(self._events[i]) for i in range(n)]

    def periods(self) -> np.ndarray:
        """The tick periods [s] since the last call."""
        n = int(self.lib.ibnlf_plant_periods(self.h, self._periods.ctypes.data,
                                             self._periods.size))
        return self._periods[:n] * 1e-9

    def diverged(self) -> tuple[np.ndarray, np.ndarray]:
        out = np.zeros(6)
        self.lib.ibnlf_plant_diverged(self.h, out.ctypes.data)
        return out[:3], out[3:]

    def error(self) -> str:
        return self.lib.ibnlf_plant_error(self.h).decode(errors='replace')

    def wait_acked(self, which: int, timeout: float) -> bool:
        return bool(self.lib.ibnlf_plant_wait_acked(self.h, which, float(timeout)))

    def stop(self) -> None:
        if self.h is not None:
            self.lib.ibnlf_plant_stop(self.h)

    def destroy(self) -> None:
        """Stop the thread and destroy its rcl entities (before the node is destroyed)."""
        if self.h is not None:
            self.lib.ibnlf_plant_destroy(self.h)
            self.h = None
