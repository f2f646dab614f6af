"""The C engine: ``engine.c`` (beside this file) built by the C compiler, loaded with ctypes.

``simulate`` (by default, or ``--engine c``), ``simulate_batch_fast``, ``study --compiled``.
``batch`` prepares the arrays, draws the noise and builds the log. Why C through ctypes: a
shared library loads in a few milliseconds, and ctypes comes with Python (the numba engine it
replaced paid 0.7 s of import and cache load per process; docs/engines.md).

Where the library comes from:

- **Built with the package.** ``setup.py``'s ``build_py`` (what ``colcon build`` and ``pip
  install`` run) compiles it next to this file as ``libibnlf_engine.so``, with a key file
  holding the hash of the source and flags it was built from. An installed package loads it
  and compiles nothing. Without a compiler the build warns and goes on (the ROS nodes need no
  C engine); the engine then says what it looked for when asked to run.
- **In a source tree** (tests, ``python -m`` from a checkout) it is built on first use into
  ``$IBNLF_CACHE_DIR``, else ``$XDG_CACHE_HOME/ibnlf_ros``, else ``~/.cache/ibnlf_ros``,
  named by a hash of the source, the compiler and the flags: a changed source builds a new
  library. The build writes a temporary file in that directory and renames it into place, so
  two processes building at once cannot leave a torn library behind.

The compiler is ``$IBNLF_CC``, else ``$CC``, else ``cc`` or ``gcc``, with ``-O2 -shared -fPIC
-ffp-contract=off`` (IEEE arithmetic as numpy's: no -ffast-math, no fused multiply-adds, so
the results match the numpy path to 1e-9). Without one the engine raises
``CompilerNotFoundError`` naming what it looked for.

The constants of a run go to the kernels as named records, ``ctypes.Structure``s
mirroring the C structs of the same names in ``engine.c`` field for field: ``IblfParams``
(the controller), ``PlantParams`` (the simulated arm), ``RbfLayout`` (the RBF network's
centres) and ``StructuredLayout`` (the structured basis, from ``StructuredBasis.layout()``).
``batch.prepare`` fills them by name (``Record.of``). The library exports the compiler's
``sizeof`` and ``offsetof`` of every field; ``library()`` checks the Structures against them
on load (``layout_mismatches``) and refuses a library that disagrees.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import sys
from pathlib import Path

__all__ = ['CompilerNotFoundError', 'CompileError', 'LayoutError', 'library', 'library_path',
           'available', 'block', 'build_packaged', 'loaded_from', 'FLAGS', 'SOURCE',
           'PACKAGED', 'IblfParams', 'PlantParams', 'RbfLayout', 'StructuredLayout', 'RECORDS',
           'c_layout', 'layout_mismatches']

SOURCE = Path(__file__).with_name('engine.c')
PACKAGED = Path(__file__).with_name('libibnlf_engine.so')     # built with the package
FLAGS = ('-O2', '-shared', '-fPIC', '-ffp-contract=off')
LIBS = ('-lm',)


class CompilerNotFoundError(RuntimeError):
    """No C compiler to build the C engine with."""


class CompileError(RuntimeError):
    """The C compiler failed on engine.c."""


class LayoutError(RuntimeError):
    """A ctypes record disagrees with the C struct it mirrors."""


_I64 = ctypes.c_int64
_D = ctypes.c_double
_P = ctypes.c_void_p


class Record(ctypes.Structure):
    """A record the kernels read (a C struct of engine.c); ``of`` fills it by field name."""

    _fields_ = []

    @classmethod
    def of(cls, **values) -> Record:
        """The record with every field given by name: a per-axis field takes a scalar or a
        sequence of its length, a pointer field a C-contiguous array (kept alive by the
        record). Raises TypeError when a field is missing or a name is not a field."""
        names = [name for name, _ in cls._fields_]
        missing = [k for k in names if k not in values]
        extra = sorted(set(values) - set(names))
        if missing or extra:
            raise TypeError(f'{cls.__name__}: expected the fields {names}; missing {missing}, '
                            f'not fields {extra}')
        r = cls()
        keep = []
        for name, kind in cls._fields_:
            v = values[name]
            if issubclass(kind, ctypes.Array):
                import numpy as np
                whole = kind._type_ is _I64          # a per-axis count
                seq = np.broadcast_to(np.asarray(v, dtype=np.int64 if whole else float),
                                      (kind._length_,))
                getattr(r, name)[:] = [int(x) if whole else float(x) for x in seq]
            elif kind is _P:
                setattr(r, name, _ptr(v))
                keep.append(v)
            elif kind is _I64:
                setattr(r, name, int(v))
            else:
                setattr(r, name, float(v))
        r._keep = keep                 # the arrays the pointers point into
        return r


class IblfParams(Record):
    """The controller: engine.c's IblfParams (see there for the units)."""

    _fields_ = [('kc', _D * 3), ('kz', _D * 3), ('kw', _D * 3), ('gamma', _D * 3),
                ('sigma', _D * 3), ('sigma_p', _D * 3), ('delta', _D * 3),
                ('effort_limit', _D * 3), ('brake_zone', _D * 3),
                ('brake_stiffness', _D * 3), ('brake_decel', _D), ('brake_gain', _D),
                ('keep_r_min', _D), ('keep_decel', _D), ('keep_gain', _D),
                ('keep_stiffness', _D), ('keep_zone', _D), ('spin_speed', _D),
                ('spin_gain', _D), ('max_adaptation_dt', _D), ('input_scale', _D * 12),
                ('freeze_on_brake', _I64), ('max_error', _D), ('regressor', _I64),
                ('reg_inv_acceleration', _D), ('reg_inv_velocity', _D),
                ('reg_inv_friction', _D), ('reg_factor_limit', _D)]


class PlantParams(Record):
    """The simulated arm: engine.c's PlantParams."""

    _fields_ = [('m2', _D), ('I1', _D), ('I2', _D), ('l1', _D), ('fv', _D), ('fc', _D),
                ('eps', _D), ('g', _D), ('dt', _D), ('effort_limit', _D * 3),
                ('substeps', _I64)]


class RbfLayout(Record):
    """The network's centres and their factored form: engine.c's RbfLayout."""

    _fields_ = [('nodes', _I64), ('centres', _P), ('centres_sq', _P), ('kidx', _P),
                ('nk', _I64), ('factored', _I64), ('fidx', _P), ('fcols', _I64),
                ('fval', _P), ('fwidth', _I64), ('fcount', _P)]


class StructuredLayout(Record):
    """The structured basis (``StructuredBasis.layout()``): engine.c's StructuredLayout."""

    _fields_ = [('lattice', _I64 * 3), ('centres_x1', _P), ('centres_x2', _P),
                ('centres_x3', _P), ('inv_width', _D * 3), ('inv_acceleration', _D),
                ('inv_velocity', _D), ('inv_friction', _D), ('factor_limit', _D),
                ('n_joints', _I64), ('factors', _I64), ('size', _I64)]


# engine.c's record numbers 0, 1, 2, 3
RECORDS = (IblfParams, PlantParams, RbfLayout, StructuredLayout)


def compiler() -> str:
    return os.environ.get('IBNLF_CC') or os.environ.get('CC') or 'cc'


def cache_dir() -> Path:
    d = os.environ.get('IBNLF_CACHE_DIR')
    if d:
        return Path(d)
    base = os.environ.get('XDG_CACHE_HOME') or os.path.join(os.path.expanduser('~'), '.cache')
    return Path(base) / 'ibnlf_ros'


def library_path(source: bytes | None = None) -> Path:
    """Where the library of this source, compiler and flags lives (built or not)."""
    if source is None:
        source = _read_source()
    h = hashlib.sha256(source)
    cc = compiler()
    # the machine and the compiler binary as well: a home shared by machines of another
    # architecture, or a compiler upgraded in place, gets its own library
    h.update('\0'.join((cc, shutil.which(cc) or '', os.uname().machine) + FLAGS + LIBS
                       + (sys.platform,)).encode())
    return cache_dir() / f'ibnlf-engine-{h.hexdigest()[:20]}.so'


def packaged_key(source: bytes) -> str:
    """What the package's library was built from: the source and the flags."""
    return hashlib.sha256(source + '\0'.join(FLAGS + LIBS).encode()).hexdigest()


def _key_file(lib: Path) -> Path:
    return lib.with_suffix('.key')


def build_packaged(dest: Path) -> Path:
    """Build the library into ``dest`` (a package directory) with its key: what setup.py's
    build runs. Raises ``CompilerNotFoundError`` or ``CompileError``."""
    source = _read_source()
    dest = Path(dest)
    target = build(source, dest / PACKAGED.name)
    _key_file(target).write_text(packaged_key(source) + '\n')
    return target


def _packaged(source: bytes) -> Path | None:
    """The package's library if it is there and was built from this source."""
    try:
        key = _key_file(PACKAGED).read_text().strip()
    except OSError:
        return None
    return PACKAGED if key == packaged_key(source) and PACKAGED.is_file() else None


def _read_source() -> bytes:
    try:
        return SOURCE.read_bytes()
    except OSError as exc:
        raise CompileError(f'the C engine\'s source {SOURCE} cannot be read ({exc}); expected '
                           f'it installed next to {Path(__file__).name}') from None


def _find_compiler() -> str:
    cc = compiler()
    path = shutil.which(cc)
    if path is None and cc == 'cc':       # no compiler named: gcc where cc is not linked
        path = shutil.which('gcc')
    if path is None:
        how = ('IBNLF_CC' if os.environ.get('IBNLF_CC') else
               'CC' if os.environ.get('CC') else 'the default')
        raise CompilerNotFoundError(
            f'--engine c needs a C compiler: {cc!r} ({how}) was not found on PATH; expected an '
            f'executable C compiler such as cc or gcc (Debian: apt-get install gcc), or '
            f'IBNLF_CC=/path/to/compiler; or the numpy path, which needs none (simulate '
            f'--engine numpy, study without --compiled).')
    return path


def build(source: bytes, target: Path) -> Path:
    """Compile ``source`` into ``target``, atomically (temporary file + rename)."""
    import subprocess
    import tempfile
    cc = _find_compiler()
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix='.ibnlf-engine-', suffix='.so', dir=target.parent)
    except OSError as exc:
        raise CompileError(f'the C engine\'s build cache {target.parent} is not writable '
                           f'({exc}); expected a writable directory: set IBNLF_CACHE_DIR or '
                           f'XDG_CACHE_HOME') from None
    os.close(fd)
    try:
        # compile the source given (the bytes that were hashed), through a private copy
        src = tmp[:-3] + '.c'
        with open(src, 'wb') as f:
            f.write(source)
        try:
            r = subprocess.run([cc, *FLAGS, '-o', tmp, src, *LIBS], capture_output=True,
                               text=True)
        except OSError as exc:
            raise CompilerNotFoundError(f'--engine c needs a C compiler: running {cc!r} '
                                        f'failed ({exc}); expected an executable C compiler '
                                        f'such as cc or gcc') from None
        finally:
            os.unlink(src)
        if r.returncode != 0:
            raise CompileError(f'{cc} {" ".join(FLAGS)} {SOURCE} exited with status '
                               f'{r.returncode}, expected 0:\n{r.stderr.strip()}')
        os.chmod(tmp, 0o755)
        os.replace(tmp, target)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return target


_LIB = None
_FROM = None


def loaded_from() -> Path | None:
    """The file the loaded library came from (None before ``library()``)."""
    return _FROM


def library() -> ctypes.CDLL:
    """The loaded C engine: the package's library, else the cache's (built first if this
    source has none yet)."""
    global _LIB, _FROM
    if _LIB is None:
        source = _read_source()
        lib = None
        path = _packaged(source)
        if path is not None:
            try:
                lib = ctypes.CDLL(str(path))
            except OSError:                # not loadable here: fall back on the cache
                lib = None
        if lib is None:
            path = library_path(source)
            if not path.is_file():
                build(source, path)
            try:
                lib = ctypes.CDLL(str(path))
            except OSError:                    # not loadable here (a home shared by other
                build(source, path)            # machines): build it again, once
                lib = ctypes.CDLL(str(path))
        _declare(lib)
        bad = [m for cls in RECORDS for m in layout_mismatches(cls, lib)]
        if bad:
            raise LayoutError(f'the C engine {path} does not lay out its records as clib.py '
                              f'does (expected every size and offset to agree): '
                              + '; '.join(bad))
        _LIB, _FROM = lib, path
    return _LIB


def _declare(lib) -> None:
    f = lib.ibnlf_block
    f.restype = ctypes.c_int
    f.argtypes = ([_I64] * 5 + [_P] * 10 + [ctypes.POINTER(IblfParams),
                                            ctypes.POINTER(RbfLayout),
                                            ctypes.POINTER(StructuredLayout),
                                            ctypes.POINTER(PlantParams)]
                  + [_P] * 6 + [_D] * 2 + [_P] * 5 + [_I64] * 3 + [_P] * 2 + [_I64] * 2)
    lib.ibnlf_record_size.restype = ctypes.c_size_t
    lib.ibnlf_record_size.argtypes = [_I64]
    lib.ibnlf_record_field.restype = ctypes.c_char_p
    lib.ibnlf_record_field.argtypes = [_I64, _I64, ctypes.POINTER(ctypes.c_size_t),
                                       ctypes.POINTER(ctypes.c_size_t)]


def c_layout(record: int, lib=None) -> tuple[int, list[tuple[str, int, int]]]:
    """What the compiler made of record ``record`` (an index of ``RECORDS``): its sizeof and
    (name, offsetof, sizeof) of each field, in declaration order."""
    if lib is None:
        lib = library()
    size = int(lib.ibnlf_record_size(record))
    fields = []
    off, sz = ctypes.c_size_t(), ctypes.c_size_t()
    while True:
        name = lib.ibnlf_record_field(record, len(fields), ctypes.byref(off), ctypes.byref(sz))
        if name is None:
            return size, fields
        fields.append((name.decode(), off.value, sz.value))


def layout_mismatches(cls, lib=None, record: int | None = None) -> list[str]:
    """How the ctypes record ``cls`` differs from its C struct (record ``RECORDS.index(cls)``
    unless given): sizes, field names in order, offsets and field sizes. Empty when they
    agree."""
    if record is None:
        record = RECORDS.index(cls)
    size, fields = c_layout(record, lib)
    ours = [(name, getattr(cls, name).offset, getattr(cls, name).size)
            for name, _ in cls._fields_]
    bad = []
    if ctypes.sizeof(cls) != size:
        bad.append(f'{cls.__name__}: sizeof {ctypes.sizeof(cls)} in ctypes, {size} in C')
    if [f[0] for f in ours] != [f[0] for f in fields]:
        bad.append(f'{cls.__name__}: fields {[f[0] for f in ours]} in ctypes, '
                   f'{[f[0] for f in fields]} in C')
    for a, b in zip(ours, fields):
        if a[0] == b[0] and a != b:
            bad.append(f'{cls.__name__}.{a[0]}: offset {a[1]} size {a[2]} in ctypes, offset '
                       f'{b[1]} size {b[2]} in C')
    return bad


def available() -> bool:
    """Whether the C engine can run: its library is built, or a compiler is there to build it."""
    if _LIB is not None:
        return True
    source = _read_source()
    if _packaged(source) is not None or library_path(source).is_file():
        return True
    try:
        _find_compiler()
    except CompilerNotFoundError:
        return False
    return True


def _ptr(a) -> int:
    import numpy as np
    # the kernels index raw C-ordered memory: anything else would be read wrongly
    if not (a.flags.c_contiguous and a.dtype in (np.float64, np.int64, np.uint8, np.bool_)):
        raise ValueError(f'the C engine needs C-contiguous float64/int64/bool arrays, got '
                         f'{a.dtype} with strides {a.strides} for shape {a.shape}')
    return a.ctypes.data


def block(st, k0: int, nb: int, nq, nv) -> None:
    """Samples k0 .. k0 + nb - 1 of the prepared run ``st`` (``batch.prepare``),
    robots split over up to ``os.cpu_count()`` threads (ctypes releases the GIL)."""
    f = library().ibnlf_block
    n = st.n
    track = -1 if st.track is None else int(st.track)
    common = (_ptr(st.q), _ptr(st.dq), _ptr(st.tau), _ptr(st.W), _ptr(st.p_hat),
              _ptr(st.S_prev), _ptr(st.om_prev), _ptr(st.dp_prev), _ptr(st.active),
              _ptr(st.m3s), ctypes.byref(st.params),
              None if st.net is None else ctypes.byref(st.net),
              None if st.lattice is None else ctypes.byref(st.lattice), ctypes.byref(st.plant),
              _ptr(st.refs), _ptr(nq), _ptr(nv), _ptr(st.d),
              _ptr(st.t_on), _ptr(st.t_off), st.dist_start, st.late_from, _ptr(st.sums),
              _ptr(st.peaks), _ptr(st.counts), _ptr(st.rec), _ptr(st.rec_flags),
              st.rec.shape[1], int(st.record), track, _ptr(st.track_out), _ptr(st.status))
    threads = min(os.cpu_count() or 1, n // 8) if n >= 16 else 1
    if threads <= 1:
        rcs = [f(k0, nb, st.steps, st.dt_ns, n, *common, 0, n)]
    else:
        import threading
        cuts = [n * j // threads for j in range(threads + 1)]
        rcs = [None] * threads

        def part(j):
            try:
                rcs[j] = f(k0, nb, st.steps, st.dt_ns, n, *common, cuts[j], cuts[j + 1])
            except BaseException as exc:          # handed to the caller below
                rcs[j] = exc
        ts = [threading.Thread(target=part, args=(j,)) for j in range(threads)]
        for t in ts:
            t.start()
        for t in ts:
            t.join()
    for rc in rcs:
        if isinstance(rc, BaseException):
            raise rc
    if any(rc != 0 for rc in rcs):
        raise MemoryError(f'the C engine could not allocate its scratch (status {rcs}, '
                          f'expected 0)')
