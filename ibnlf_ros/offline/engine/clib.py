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
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import sys
from pathlib import Path

__all__ = ['CompilerNotFoundError', 'CompileError', 'library', 'library_path', 'available',
           'block', 'build_packaged', 'loaded_from', 'FLAGS', 'SOURCE', 'PACKAGED']

SOURCE = Path(__file__).with_name('engine.c')
PACKAGED = Path(__file__).with_name('libibnlf_engine.so')     # built with the package
FLAGS = ('-O2', '-shared', '-fPIC', '-ffp-contract=off')
LIBS = ('-lm',)


class CompilerNotFoundError(RuntimeError):
    """No C compiler to build the C engine with."""


class CompileError(RuntimeError):
    """The C compiler failed on engine.c."""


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
            f'IBNLF_CC=/path/to/compiler; or --engine numpy, which needs none.')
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
_I64 = ctypes.c_int64
_D = ctypes.c_double
_P = ctypes.c_void_p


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
        f = lib.ibnlf_block
        f.restype = ctypes.c_int
        f.argtypes = ([_I64] * 5 + [_P] * 11 + [_I64] + [_P] * 3 + [_I64] * 2 + [_P]
                      + [_I64] + [_P] + [_I64] + [_P] * 3 + [_I64] + [_P] * 6 + [_D] * 3
                      + [_P] * 5 + [_I64] * 3 + [_P] * 2 + [_I64] * 2)
        _LIB, _FROM = lib, path
    return _LIB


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
              _ptr(st.m3s), _ptr(st.cp), st.nodes, _ptr(st.ck), _ptr(st.ck2), _ptr(st.kidx),
              st.kidx.size, int(st.factored), _ptr(st.fidx), st.fidx.shape[1], _ptr(st.fval),
              st.fval.shape[1], _ptr(st.fcount), _ptr(st.pl), _ptr(st.lim_plant),
              st.substeps, _ptr(st.refs), _ptr(nq), _ptr(nv), _ptr(st.d), _ptr(st.t_on),
              _ptr(st.t_off), st.dist_start, st.late_from, st.max_dt, _ptr(st.sums),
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
        raise MemoryError(f'the C engine could not allocate its scratch of '
                          f'{st.fval.size} doubles (status {rcs}, expected 0)')
