"""Building the compiled hot path (``hotpath_rt.c`` + the C engine's ``engine.c``) against
rcl: the ROS prefix, the command, the key and an atomic build. Standard library only:
``setup.py`` loads this file directly (the package is not importable while it builds), and
``rt.py`` uses it at run time. See rt.py's docstring.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

__all__ = ['BuildError', 'ros_prefix', 'key', 'build', 'build_packaged', 'FLAGS', 'LIBS',
           'PACKAGED_NAME', 'compiler']

FLAGS = ('-O2', '-shared', '-fPIC', '-ffp-contract=off', '-pthread')
LIBS = ('-lrcl', '-lrcutils', '-lrmw', '-lrosidl_runtime_c',
        '-lsensor_msgs__rosidl_typesupport_c', '-lsensor_msgs__rosidl_generator_c',
        '-lstd_msgs__rosidl_typesupport_c', '-lstd_msgs__rosidl_generator_c', '-lm')
HEADER = Path('include') / 'rcl' / 'rcl' / 'rcl.h'
PACKAGED_NAME = 'libibnlf_hotpath.so'


class BuildError(RuntimeError):
    """The hot path cannot be built here; the text says what was looked for."""


def compiler() -> str:
    return os.environ.get('IBNLF_CC') or os.environ.get('CC') or 'cc'


def _find_compiler() -> str:
    cc = compiler()
    path = shutil.which(cc)
    if path is None and cc == 'cc':
        path = shutil.which('gcc')
    if path is None:
        raise BuildError(f'hot_path compiled needs a C compiler: {cc!r} was not found on PATH; '
                         f'expected cc or gcc (Debian: apt-get install gcc), or '
                         f'IBNLF_CC=/path/to/compiler; or hot_path python, which needs none')
    return path


def ros_prefix() -> Path:
    """The first of $AMENT_PREFIX_PATH and rclpy's own prefix with rcl's headers and lib."""
    seen = [Path(p) for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
    try:
        import importlib.util
        spec = importlib.util.find_spec('rclpy')
        if spec is not None and spec.origin:
            # <prefix>/lib/pythonX.Y/site-packages/rclpy/__init__.py
            seen.append(Path(spec.origin).resolve().parents[4])
    except (ImportError, IndexError, ValueError):
        pass
    for p in seen:
        if (p / HEADER).is_file() and (p / 'lib' / 'librcl.so').is_file():
            return p
    raise BuildError(f'hot_path compiled needs rcl\'s C headers and library: looked for '
                     f'{HEADER} and lib/librcl.so under '
                     f'{[str(p) for p in seen] or "(no AMENT_PREFIX_PATH, no rclpy)"}; expected a '
                     f'ROS 2 Jazzy prefix (e.g. /opt/ros/jazzy), or hot_path python')


def sources(engine_c: Path, hotpath_c: Path) -> bytes:
    try:
        return Path(hotpath_c).read_bytes() + b'\0' + Path(engine_c).read_bytes()
    except OSError as exc:
        raise BuildError(f'the hot path\'s sources cannot be read ({exc}); expected '
                         f'{hotpath_c} and {engine_c}') from None


def key(source: bytes, prefix: Path) -> str:
    h = hashlib.sha256(source)
    cc = compiler()
    h.update('\0'.join((cc, shutil.which(cc) or '', os.uname().machine, str(prefix),
                        sys.platform) + FLAGS + LIBS).encode())
    return h.hexdigest()


def build(engine_c: Path, hotpath_c: Path, prefix: Path, target: Path) -> Path:
    """Compile into ``target`` atomically (temporary file + rename)."""
    cc = _find_compiler()
    target = Path(target)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix='.ibnlf-hotpath-', suffix='.so', dir=target.parent)
    except OSError as exc:
        raise BuildError(f'the hot path\'s build directory {target.parent} is not writable '
                         f'({exc}); set IBNLF_CACHE_DIR') from None
    os.close(fd)
    inc = sorted(str(d) for d in (prefix / 'include').iterdir() if d.is_dir())
    lib = str(prefix / 'lib')
    cmd = [cc, *FLAGS, f'-I{Path(engine_c).parent}', *[f'-I{d}' for d in inc], '-o', tmp,
           str(hotpath_c), f'-L{lib}', f'-Wl,-rpath,{lib}', '-Wl,--disable-new-dtags', *LIBS]
    try:
        try:
            r = subprocess.run(cmd, capture_output=True, text=True)
        except OSError as exc:
            raise BuildError(f'running {cc!r} failed ({exc}); expected a C compiler') from None
        if r.returncode != 0:
            raise BuildError(f'{cc} {hotpath_c} exited with status {r.returncode}, expected '
                             f'0:\n{r.stderr.strip()[-3000:]}')
        os.chmod(tmp, 0o755)
        os.replace(tmp, target)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return target


def build_packaged(dest: Path, engine_c: Path, hotpath_c: Path) -> Path:
    """Build ``PACKAGED_NAME`` into ``dest`` with its key file (setup.py's build)."""
    source, prefix = sources(engine_c, hotpath_c), ros_prefix()
    target = build(engine_c, hotpath_c, prefix, Path(dest) / PACKAGED_NAME)
    target.with_suffix('.key').write_text(key(source, prefix) + '\n')
    return target
