"""The controller's compiled 1 kHz path (``hot_path: compiled``): ``hotpath_rt.c`` beside this
file, which #includes the offline engine's ``engine.c`` (the same law, not a copy), built
against rcl and loaded with ctypes. See hotpath_rt.c for the thread and docs/performance.md
for the design and the measurements.

Where the library comes from (as ``offline/engine/clib.py``): built with the package
(``setup.py`` build_py: ``libibnlf_hotpath.so`` with a key file of the sources' hash), else on
first use into the C engine's cache (``$IBNLF_CACHE_DIR``, ``$XDG_CACHE_HOME/ibnlf_ros`` or
``~/.cache/ibnlf_ros``), named by a hash of both sources, the compiler, the flags and the ROS
prefix, written to a temporary file and renamed into place. The ROS prefix is the first of
``$AMENT_PREFIX_PATH`` and the prefix rclpy is installed in that holds rcl's headers
(``include/rcl/rcl/rcl.h``) and ``lib/librcl.so``; ``HotPathUnavailable`` names what was
looked for when there is none, or no compiler.

``HotPath`` is the Python side of one C thread: the hand-over (models, references,
requests) and the drain of its per-sample records. No rclpy internals: it takes the rcl
handles rclpy documents (``Node.handle.pointer``, ``Context.handle.pointer``).
"""

from __future__ import annotations

import ctypes
from pathlib import Path

import numpy as np

from ..offline.engine import clib
from ..offline.engine.one import CompiledModel, OneStep
from . import rt_build

__all__ = ['HotPathUnavailable', 'HotPath', 'library', 'ros_prefix', 'RtRecord',
           'K_STEP', 'K_BAD_STATE', 'K_STALE', 'K_REFUSED', 'F_HOLD', 'F_NO_REFERENCE',
           'R_ACTIVATE', 'R_DEACTIVATE', 'R_RESET', 'R_FREEZE', 'R_THAW', 'R_SNAPSHOT',
           'R_CLEAR', 'trajectory_record', 'build_packaged']

SOURCE = Path(__file__).with_name('hotpath_rt.c')
PACKAGED = Path(__file__).with_name(rt_build.PACKAGED_NAME)

K_STEP, K_BAD_STATE, K_STALE, K_REFUSED = 0, 1, 2, 3
F_HOLD, F_NO_REFERENCE = 1, 2
F_DOMAIN = 3          # K_REFUSED: an input not finite or beyond +-1e6 (hotpath_rt.c)
B_LENGTHS, B_DUPLICATE, B_MISSING, B_NOT_FINITE = 1, 2, 3, 4
R_ACTIVATE, R_DEACTIVATE, R_RESET, R_FREEZE, R_THAW, R_SNAPSHOT, R_STOP, R_CLEAR = \
    1, 2, 4, 8, 16, 32, 64, 128


class HotPathUnavailable(RuntimeError):
    """The compiled hot path cannot be built or loaded here; the text says what is missing."""


_D = ctypes.c_double
_I64 = ctypes.c_int64
_P = ctypes.c_void_p


class RtModel(ctypes.Structure):
    _fields_ = [('P', clib.IblfParams), ('net', _P), ('lat', _P), ('same', _P), ('E', _P),
                ('W', _P), ('p_hat', _P), ('S_prev', _P), ('om_prev', _P), ('dp_prev', _P),
                ('active', _P), ('snap_W', _P), ('snap_p', _P), ('nodes', _I64),
                ('s_row', _I64), ('weight_initial', _D), ('p_hat_initial', _D * 3),
                ('l1', _D), ('state_timeout', _D), ('resync_after', _D), ('hold_last', _I64),
                ('gen', _I64)]


class RtTraj(ctypes.Structure):
    _fields_ = [('id', _I64), ('start_ns', _I64), ('start_now', _I64), ('npts', _I64),
                ('degree', _I64), ('t', _P), ('x', _P), ('v', _P), ('a', _P), ('h', _P)]


class RtRecord(ctypes.Structure):
    _fields_ = [('kind', _I64), ('stamp_ns', _I64), ('now_ns', _I64), ('gen', _I64),
                ('flags', _I64), ('code', _I64), ('step_ns', _I64), ('dt', _D),
                ('tau', _D * 3), ('xd', _D * 3),
                ('dxd', _D * 3), ('ddxd', _D * 3), ('q', _D * 3), ('dq', _D * 3),
                ('info', _D * 6), ('d', OneStep), ('names', ctypes.c_char * 256)]


# -- the build (rt_build.py) --------------------------------------------------------------
def ros_prefix() -> Path:
    try:
        return rt_build.ros_prefix()
    except rt_build.BuildError as exc:
        raise HotPathUnavailable(str(exc)) from None


def build_packaged(dest: Path) -> Path:
    return rt_build.build_packaged(dest, clib.SOURCE, SOURCE)


_LIB = None


def library() -> ctypes.CDLL:
    """The loaded hot-path library (built first when this source has none)."""
    global _LIB
    if _LIB is not None:
        return _LIB
    try:
        path = rt_build.library_path(clib.SOURCE, SOURCE, PACKAGED, clib.cache_dir(),
                                     'ibnlf-hotpath')
    except rt_build.BuildError as exc:
        raise HotPathUnavailable(str(exc)) from None
    try:
        lib = ctypes.CDLL(str(path))
    except OSError as exc:
        raise HotPathUnavailable(f'the hot path library {path} does not load: {exc}') from None
    _declare(lib)
    sizes = [int(lib.ibnlf_rt_sizes(i)) for i in range(3)]
    ours = [ctypes.sizeof(c) for c in (RtModel, RtTraj, RtRecord)]
    if sizes != ours or int(lib.ibnlf_rt_sizes(3)) != RtRecord.d.offset or \
            int(lib.ibnlf_rt_sizes(4)) != RtModel.gen.offset:
        raise HotPathUnavailable(f'the hot path library {path} lays out its records as '
                                 f'{sizes} bytes, rt.py as {ours}: expected them equal')
    bad = [m for cls in clib.RECORDS for m in clib.layout_mismatches(cls, lib)]
    if bad:
        raise HotPathUnavailable('; '.join(bad))
    _LIB = lib
    return lib


def _declare(lib) -> None:
    from ..offline.engine.one import declare_step_one
    declare_step_one(lib)
    clib._declare(lib)
    lib.ibnlf_rt_sizes.restype = ctypes.c_size_t
    lib.ibnlf_rt_sizes.argtypes = [_I64]
    lib.ibnlf_rt_create.restype = _P
    lib.ibnlf_rt_create.argtypes = [_P, _P, ctypes.POINTER(ctypes.c_char_p), _I64, _I64, _I64,
                                    ctypes.c_char_p, ctypes.c_size_t]
    for name, res, args in (
            ('ibnlf_rt_start', ctypes.c_int, [_P]),
            ('ibnlf_rt_wake', None, [_P]),
            ('ibnlf_rt_set_model', _I64, [_P, ctypes.POINTER(RtModel)]),
            ('ibnlf_rt_add_reference', ctypes.c_int, [_P, ctypes.POINTER(RtTraj)]),
            ('ibnlf_rt_state_sub', _P, [_P]),
            ('ibnlf_rt_sub_ports', ctypes.c_int, [_P, _P, ctypes.c_int]),
            ('ibnlf_rt_request', ctypes.c_int, [_P, ctypes.c_uint, _D]),
            ('ibnlf_rt_drain', _I64, [_P, _P, _I64]),
            ('ibnlf_rt_last_x', ctypes.c_int, [_P, _P]),
            ('ibnlf_rt_retired', _I64, [_P, _P, _I64]),
            ('ibnlf_rt_counter', _I64, [_P, _I64]),
            ('ibnlf_rt_stop', None, [_P]),
            ('ibnlf_rt_publish_zero', None, [_P]),
            ('ibnlf_rt_wait_acked', ctypes.c_int, [_P, _D]),
            ('ibnlf_rt_destroy', None, [_P]),
            ('ibnlf_rt_error', ctypes.c_char_p, [_P]),
            ('ibnlf_rt_offline', _P, []),
            ('ibnlf_rt_sample_reference', ctypes.c_int, [_P, _I64, _P]),
            ('ibnlf_rt_offline_free', None, [_P]),
            ('ibnlf_rt_offline_set', None, [_P, ctypes.c_int, ctypes.c_int]),
            ('ibnlf_rt_push_record', ctypes.c_int, [_P, _I64]),
            ('ibnlf_rt_time_steps', None, [ctypes.POINTER(RtModel), _I64, _P, _P, _P, _D,
                                           _P])):
        f = getattr(lib, name)
        f.restype = res
        f.argtypes = args


def trajectory_record(traj, start_ns: int | None, tid: int):
    """(RtTraj, the arrays it points into) of a PointTrajectory starting at ``start_ns``
    (None: now)."""
    t = np.ascontiguousarray(traj.t, dtype=float)
    x = np.ascontiguousarray(traj.x, dtype=float)
    keep = [t, x]
    r = RtTraj(id=tid, start_ns=0 if start_ns is None else int(start_ns),
               start_now=int(start_ns is None), npts=t.size, degree=int(traj.degree),
               t=t.ctypes.data, x=x.ctypes.data)
    if t.size > 1:
        # the points, not a coefficient table: the C thread builds a segment's polynomial
        # when it samples it, as PointTrajectory does (no 14 MB table per 100,000 points)
        v = np.ascontiguousarray(traj.v, dtype=float)
        a = np.ascontiguousarray(traj.a, dtype=float)
        h = np.ascontiguousarray(traj._h, dtype=float)
        keep += [v, a, h]
        r.v, r.a, r.h = v.ctypes.data, a.ctypes.data, h.ctypes.data
    return r, keep


def model_record(core: CompiledModel, settings, gen: int):
    """(RtModel, the objects it points into) of ``core`` and the supervisor settings."""
    st = core.state
    snap_W = np.zeros_like(st.W[0])
    snap_p = np.zeros(3)
    m = RtModel(P=core.record, net=None if core.net is None else ctypes.addressof(core.net),
                lat=None if core.lat is None else ctypes.addressof(core.lat),
                same=core.same.ctypes.data, E=core.E.ctypes.data, W=st.W.ctypes.data,
                p_hat=st.p_hat.ctypes.data, S_prev=st.S.ctypes.data,
                om_prev=st.omega.ctypes.data, dp_prev=st.dp.ctypes.data,
                active=st.active.ctypes.data, snap_W=snap_W.ctypes.data,
                snap_p=snap_p.ctypes.data, nodes=core.nodes, s_row=st.S.shape[1],
                weight_initial=float(core.params.weight_initial),
                p_hat_initial=tuple(float(v) for v in core.params.p_hat_initial),
                l1=float(core.kinematics.l1), state_timeout=float(settings.state_timeout),
                resync_after=float(settings.resync_after),
                hold_last=int(settings.fault_action == 'hold_last'), gen=gen)
    keep = (core.net, core.lat, core.record, core.same, core.E, st.W, st.p_hat, st.S,
            st.omega, st.dp, st.active, snap_W, snap_p)
    return m, keep


class HotPath:
    """One C thread serving /joint_states -> step -> /effort_controller/commands on ``node``
    (see hotpath_rt.c). Everything here runs in Python threads and never waits for a sample
    except where it says so (``request`` with a wait)."""

    RING_READ = 4096

    def __init__(self, node, joints, lossless: bool, depth: int) -> None:
        self.lib = library()
        if len(joints) != 3:
            raise HotPathUnavailable(f'the compiled hot path commands 3 joints, got {joints}')
        err = ctypes.create_string_buffer(1100)
        names = (ctypes.c_char_p * 3)(*[j.encode() for j in joints])
        h = self.lib.ibnlf_rt_create(node.handle.pointer, node.context.handle.pointer, names,
                                     3, int(bool(lossless)), int(depth), err, len(err))
        if not h:
            raise HotPathUnavailable(f'the compiled hot path could not create its rcl '
                                     f'entities: {err.value.decode(errors="replace")}')
        self.h = h
        self._models: dict[int, tuple] = {}   # gen -> (RtModel, arrays it points into)
        self._trajs: dict[int, tuple] = {}    # id -> (RtTraj, arrays, peak)
        self._gen = 0
        self._next_id = 1
        self._buf = (RtRecord * self.RING_READ)()
        # numpy's view of the buffer, made once: np.ctypeslib.as_array builds the dtype from
        # the ctypes structure again on each call (about 0.4 ms, every drain)
        self._buf_view = np.ctypeslib.as_array(self._buf)
        self._ids = (ctypes.c_int64 * 1024)()
        if self.lib.ibnlf_rt_start(h) != 0:
            self.lib.ibnlf_rt_destroy(h)
            self.h = None
            raise HotPathUnavailable('the compiled hot path could not start its thread')

    # -- hand-over (executor thread) ------------------------------------------------------
    def set_model(self, core: CompiledModel, settings) -> int:
        """Hand ``core`` (its params, NN and adaptive arrays) and the supervisor settings
        over; they apply from the next sample. Returns the model's gen."""
        self._gen += 1
        m, keep = model_record(core, settings, self._gen)
        self._models[self._gen] = (m, keep)
        unused = int(self.lib.ibnlf_rt_set_model(self.h, ctypes.byref(m)))
        if unused:
            self._models.pop(unused, None)
        return self._gen

    def add_reference(self, start_ns: int | None, traj, peak) -> bool:
        """Hand a trajectory over for the next sample; False when too many wait already."""
        tid = self._next_id
        r, keep = trajectory_record(traj, start_ns, tid)
        self._trajs[tid] = (r, keep, np.asarray(peak, dtype=float))
        if self.lib.ibnlf_rt_add_reference(self.h, ctypes.byref(r)) != 0:
            del self._trajs[tid]
            return False
        self._next_id += 1
        return True

    def state_flow_ports(self, other=None) -> list[int]:
        """The transport ports of the /joint_states subscription's network flow endpoints
        (or, with ``other``, of that rclpy subscription): the state asks for a flow of its own,
        so that no other topic's fragments (an 18 MB reference) queue before it."""
        if self.h is None:
            raise HotPathUnavailable('the compiled hot path was destroyed')
        sub = self.lib.ibnlf_rt_state_sub(self.h) if other is None else other.handle.pointer
        ports = (ctypes.c_int * 16)()
        n = self.lib.ibnlf_rt_sub_ports(sub, ports, 16)
        if n < 0:
            raise HotPathUnavailable('rcl_subscription_get_network_flow_endpoints failed')
        return list(ports[:min(n, 16)])

    def pending_references(self) -> int:
        return len(self._trajs)

    def last_x(self):
        """The x of the last sample stepped (None before the first), read from the C thread
        without waiting for the drain: it is there before that sample's command goes out."""
        out = np.zeros(3)
        if self.h is None:                      # destroyed
            return None
        return out if self.lib.ibnlf_rt_last_x(self.h, out.ctypes.data) else None

    def peak(self):
        """max |x_d| of the trajectories handed over and not yet replaced (None: none)."""
        peaks = [v[2] for v in list(self._trajs.values())]
        return np.max(peaks, axis=0) if peaks else None

    def request(self, bits: int, wait: float = 0.0) -> bool:
        """Request bits (R_*), served between samples; with ``wait`` > 0 wait that long
        for them (the GIL is released meanwhile)."""
        return bool(self.lib.ibnlf_rt_request(self.h, bits, float(wait)))

    def snapshot(self, timeout: float = 2.0):
        """(W (3, l), p_hat (3,)) copied by the C thread between samples, or None."""
        gen = int(self.lib.ibnlf_rt_counter(self.h, 4))
        if not self.request(R_SNAPSHOT, timeout):
            return None
        gen = int(self.lib.ibnlf_rt_counter(self.h, 4)) or gen
        entry = self._models.get(gen)
        if entry is None:
            return None
        return entry[1][11].copy(), entry[1][12].copy()

    # -- the drain (main thread) ----------------------------------------------------------
    def drain(self) -> np.ndarray:
        """The records of the samples since the last call (a structured array), and the
        retired models and trajectories freed."""
        n = int(self.lib.ibnlf_rt_drain(self.h, ctypes.addressof(self._buf), self.RING_READ))
        out = self._buf_view[:n].copy() if n else None
        k = int(self.lib.ibnlf_rt_retired(self.h, ctypes.addressof(self._ids), 1024))
        for i in self._ids[:k]:
            if i > 0:
                self._trajs.pop(int(i), None)
            else:
                self._models.pop(int(-i), None)
        return out

    def counter(self, which: int) -> int:
        return int(self.lib.ibnlf_rt_counter(self.h, which))

    @property
    def dropped(self) -> int:
        return self.counter(0)

    @property
    def ignored(self) -> int:
        return self.counter(1)

    @property
    def running(self) -> bool:
        return self.h is not None and self.counter(6) != 0

    def subscription_count(self) -> int:
        return self.counter(7)

    def error(self) -> str:
        return self.lib.ibnlf_rt_error(self.h).decode(errors='replace')

    def wait_acked(self, timeout: float) -> bool:
        return bool(self.lib.ibnlf_rt_wait_acked(self.h, float(timeout)))

    def stop_commanding(self, timeout: float = 2.0) -> bool:
        """Deactivate: the C thread publishes one zero effort as the last command and
        stops commanding; a thread that no longer runs gets it published here."""
        if self.running and self.request(R_DEACTIVATE, timeout):
            return True
        self.lib.ibnlf_rt_publish_zero(self.h)
        return False

    def destroy(self) -> None:
        """Stop the thread and destroy its rcl entities (before the node is destroyed)."""
        if self.h is not None:
            self.lib.ibnlf_rt_destroy(self.h)
            self.h = None
