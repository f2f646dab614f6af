"""Building the compiled hot paths against rcl: the controller's (``hotpath_rt.c``) and the
simulated plant's (``sim_plant/plant_rt.c``), each one translation unit that #includes the C
engine's ``engine.c``. The ROS prefix, the command, the key, an atomic build and where the
library is found (``library_path``). Standard library only: ``setup.py`` loads this file
directly (the package is not importable while it builds), and ``rt.py`` and
``sim_plant/compiled.py`` use it at run time. See rt.py's docstring.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

__all__ = ['BuildError', 'ros_prefix', 'key', 'packaged_key', 'build', 'build_packaged',
           'library_path',
           'FLAGS', 'LIBS', 'PLANT_LIBS', 'PACKAGED_NAME', 'PLANT_PACKAGED_NAME', 'compiler']

FLAGS = ('-O2', '-shared', '-fPIC', '-ffp-contract=off', '-pthread')
LIBS = ('-lrcl', '-lrcutils', '-lrmw', '-lrosidl_runtime_c',
        '-lsensor_msgs__rosidl_typesupport_c', '-lsensor_msgs__rosidl_generator_c',
        '-lstd_msgs__rosidl_typesupport_c', '-lstd_msgs__rosidl_generator_c', '-lm')
HEADER = Path('include') / 'rcl' / 'rcl' / 'rcl.h'
PACKAGED_NAME = 'libibnlf_hotpath.so'
# the plant's: /joint_states, /clock and ~/end_effector out, the commands in
PLANT_LIBS = ('-lrcl', '-lrcutils', '-lrmw', '-lrosidl_runtime_c',
              '-lsensor_msgs__rosidl_typesupport_c', '-lsensor_msgs__rosidl_generator_c',
              '-lstd_msgs__rosidl_typesupport_c', '-lstd_msgs__rosidl_generator_c',
              '-lrosgraph_msgs__rosidl_typesupport_c', '-lrosgraph_msgs__rosidl_generator_c',
              '-lgeometry_msgs__rosidl_typesupport_c', '-lgeometry_msgs__rosidl_generator_c',
              '-lbuiltin_interfaces__rosidl_generator_c', '-lm')
PLANT_PACKAGED_NAME = 'libibnlf_plant.so'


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


def packaged_key(source: bytes, prefix: Path, libs: tuple = LIBS) -> str:
    """What a packaged library was built from: the sources, the machine, the ROS prefix, the
    flags and libraries; not the compiler, so that an install without one (a robot's PC), or
    a shell with another CC, still loads the library the package was built with."""
    h = hashlib.sha256(source)
    h.update('\0'.join((os.uname().machine, str(prefix), sys.platform) + FLAGS
                       + tuple(libs)).encode())
    return h.hexdigest()


def key(source: bytes, prefix: Path, libs: tuple = LIBS) -> str:
    """A cache build's key: ``packaged_key`` and the compiler (name and binary), so that a
    compiler changed in place gets a library of its own."""
    cc = compiler()
    h = hashlib.sha256(packaged_key(source, prefix, libs).encode())
    h.update('\0'.join((cc, shutil.which(cc) or '')).encode())
    return h.hexdigest()


def build(engine_c: Path, hotpath_c: Path, prefix: Path, target: Path,
          libs: tuple = LIBS) -> Path:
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
           str(hotpath_c), f'-L{lib}', f'-Wl,-rpath,{lib}', '-Wl,--disable-new-dtags', *libs]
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


def build_packaged(dest: Path, engine_c: Path, hotpath_c: Path, name: str = PACKAGED_NAME,
                   libs: tuple = LIBS) -> Path:
    """Build ``name`` into ``dest`` with its key file (setup.py's build)."""
    source, prefix = sources(engine_c, hotpath_c), ros_prefix()
    target = build(engine_c, hotpath_c, prefix, Path(dest) / name, libs)
    target.with_suffix('.key').write_text(packaged_key(source, prefix, libs) + '\n')
    return target


def library_path(engine_c: Path, source_c: Path, packaged: Path, cache: Path, stem: str,
                 libs: tuple = LIBS) -> Path:
    """The library of ``source_c`` (+ ``engine_c``): ``packaged`` when its key file matches
    these sources, flags and ROS prefix (``packaged_key``: whatever the compiler here, or
    none), else ``cache/<stem>-<key>.so``, built there first when missing. BuildError names
    what is missing."""
    source = sources(engine_c, source_c)
    prefix = ros_prefix()
    try:
        if packaged.with_suffix('.key').read_text().strip() == \
                packaged_key(source, prefix, libs) and packaged.is_file():
            return packaged
    except OSError:
        pass
    path = Path(cache) / f'{stem}-{key(source, prefix, libs)[:20]}.so'
    if not path.is_file():
        build(engine_c, source_c, prefix, path, libs)
    return path
