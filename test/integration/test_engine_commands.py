"""The commands on the C engine, as a user runs them: `simulate` (the compiled engine by
default, `--engine numpy|c`, no compiler), `study --compiled-engine`, and the installed
package, which carries its library and compiles nothing."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from ibnlf_ros.offline.engine import clib as cengine


@pytest.fixture(scope='module')
def c_cache(tmp_path_factory):
    """A private build cache: the commands build the library themselves, never reuse a stale
    one."""
    return tmp_path_factory.mktemp('engine-cache')


def test_simulate_cli_c_engine_writes_what_the_numpy_path_writes(tmp_path, c_cache):
    env_out = {}
    for engine in ('numpy', 'c'):
        out = tmp_path / engine
        r = subprocess.run([sys.executable, '-m', 'ibnlf_ros.offline.simulate', 'paper',
                            '--duration', '0.5', '--engine', engine, '--no-figure', '--out',
                            str(out)],
                           capture_output=True, text=True, timeout=300,
                           env={**os.environ, 'IBNLF_CACHE_DIR': str(c_cache)})
        assert r.returncode == 0, r.stderr
        assert (out / 'metrics.json').is_file() and not (out / 'figure.png').exists()
        env_out[engine] = out
    a = np.load(env_out['numpy'] / 'run.npz')
    b = np.load(env_out['c'] / 'run.npz')
    assert sorted(a.files) == sorted(b.files)
    for k in a.files:
        assert a[k].shape == b[k].shape and a[k].dtype == b[k].dtype, k
        if a[k].dtype == bool:
            assert np.array_equal(a[k], b[k]), k
        else:
            assert np.allclose(a[k], b[k], rtol=0, atol=1e-9 * max(1.0, np.abs(a[k]).max())), k
    ma = json.loads((env_out['numpy'] / 'metrics.json').read_text())
    mb = json.loads((env_out['c'] / 'metrics.json').read_text())
    assert ma.keys() == mb.keys()
    for k in ma:
        if k in ('wall_time', 'engine'):
            continue
        if isinstance(ma[k], (str, bool)) or ma[k] is None:
            assert ma[k] == mb[k], k
        else:
            assert np.allclose(np.asarray(ma[k], float), np.asarray(mb[k], float),
                               rtol=1e-9, atol=1e-12, equal_nan=True), k


def test_simulate_cli_without_a_compiler_says_what_is_missing(tmp_path):
    r = subprocess.run([sys.executable, '-m', 'ibnlf_ros.offline.simulate', 'paper', '--duration',
                        '0.01', '--engine', 'c', '--no-figure', '--out', str(tmp_path / 'o')],
                       capture_output=True, text=True, timeout=300,
                       env={**os.environ, 'IBNLF_CACHE_DIR': str(tmp_path),
                            'IBNLF_CC': '/nonexistent/cc'})
    assert r.returncode == 2, r.stderr
    assert "--engine c needs a C compiler: '/nonexistent/cc'" in r.stderr


def test_the_c_process_imports_no_heavy_modules(tmp_path, c_cache):
    """simulate --engine c --no-figure: no matplotlib, pinocchio, dask or rclpy."""
    code = ('import sys, runpy; sys.argv = ["simulate", "paper", "--duration", "0.01", '
            f'"--engine", "c", "--no-figure", "--out", {str(tmp_path)!r}]\n'
            'try:\n    runpy.run_module("ibnlf_ros.offline.simulate", run_name="__main__")\n'
            'except SystemExit as e:\n    assert not e.code, e.code\n'
            'bad = sorted(m for m in sys.modules if m.split(".")[0] in '
            '("numba", "matplotlib", "pinocchio", "dask", "distributed", "rclpy", "scipy"))\n'
            'print(bad)')
    r = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                       timeout=300, env={**os.environ, 'IBNLF_CACHE_DIR': str(c_cache)})
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().splitlines()[-1] == '[]'


def test_study_cli_takes_the_compiled_engine(tmp_path, c_cache):
    r = subprocess.run([sys.executable, '-m', 'ibnlf_ros.offline.study', 'tuned', '--laws', 'iblf',
                        '--runs', '2', '--chunk', '2', '--duration', '0.05',
                        '--compiled-engine', 'c', '--out', str(tmp_path / 's')],
                       capture_output=True, text=True, timeout=300,
                       env={**os.environ, 'IBNLF_CACHE_DIR': str(c_cache)})
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / 's' / 'study.json').read_text())['compiled'] is True


def test_simulate_runs_the_compiled_engine_by_default_and_says_so(tmp_path, c_cache):
    env = {**os.environ, 'IBNLF_CACHE_DIR': str(c_cache)}
    r = subprocess.run([sys.executable, '-m', 'ibnlf_ros.offline.simulate', 'paper',
                        '--duration', '0.05', '--no-figure', '--out', str(tmp_path / 'a')],
                       capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode == 0, r.stderr
    assert 'simulate: engine c (the compiled engine; --engine numpy runs' in r.stderr
    assert json.loads((tmp_path / 'a' / 'metrics.json').read_text())['engine'] == 'c'
    r = subprocess.run([sys.executable, '-m', 'ibnlf_ros.offline.simulate', 'paper',
                        '--duration', '0.05', '--no-figure', '--engine', 'numpy', '--out',
                        str(tmp_path / 'b')], capture_output=True, text=True, timeout=300,
                       env=env)
    assert r.returncode == 0 and 'simulate: engine numpy (the reference), as asked' in r.stderr
    assert json.loads((tmp_path / 'b' / 'metrics.json').read_text())['engine'] == 'numpy'


def test_the_installed_package_carries_its_library_and_compiles_nothing(tmp_path):
    """colcon build (setup.py's build_py) builds the library with the package: the installed
    simulate runs the C engine with no compiler and an empty cache."""
    from rosutil import LIB, require_install
    require_install()
    site = next(LIB.parent.glob('python3*/site-packages'))
    lib = site / 'ibnlf_ros' / 'offline' / 'engine' / cengine.PACKAGED.name
    assert lib.is_file() and lib.with_suffix('.key').is_file()
    cache = tmp_path / 'cache'
    env = {**os.environ, 'IBNLF_CACHE_DIR': str(cache), 'IBNLF_CC': '/nonexistent/cc'}
    env.pop('CC', None)
    r = subprocess.run([str(LIB / 'simulate'), 'paper', '--duration', '0.05', '--no-figure',
                        '--out', str(tmp_path / 'o')], capture_output=True, text=True,
                       timeout=300, env=env, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert 'simulate: engine c (the compiled engine' in r.stderr
    assert not cache.exists() or not list(cache.iterdir())
