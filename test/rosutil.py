"""Helpers for tests that run real nodes over DDS on localhost.

Every helper keeps DDS on loopback (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST), gives each
test its own ROS_DOMAIN_ID and a temporary ROS_LOG_DIR, starts each process in its own
process group and stops it with SIGINT to that group.
"""

from __future__ import annotations

import itertools
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _install_prefix() -> tuple[Path, str]:
    """The install prefix of ibnlf_ros and how it was found.

    As ``ros2 run`` finds it: through the ament index on AMENT_PREFIX_PATH, which
    ``source install/setup.bash`` (``./run-tests`` does it) and ``colcon test`` set up, so the
    tests run against the package of whatever workspace they are in. Only when the
    environment has none (a plain ``pytest`` in a shell that sourced nothing) this checkout's
    ``install/`` is used."""
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_prefix
    except ImportError:
        return ROOT / 'install' / 'ibnlf_ros', 'checkout'
    try:
        return Path(get_package_prefix('ibnlf_ros')), 'AMENT_PREFIX_PATH'
    except (PackageNotFoundError, ValueError, LookupError, OSError):
        return ROOT / 'install' / 'ibnlf_ros', 'checkout'


INSTALL, INSTALL_FOUND_BY = _install_prefix()
LIB = INSTALL / 'lib' / 'ibnlf_ros'
EXECUTABLES = ('controller', 'plant', 'reference', 'record', 'play', 'analyze', 'replay',
               'simulate', 'demo', 'montecarlo', 'study', 'live')
# ROS domains 100-199, 100 per run: a test takes the next one. Under pytest-xdist each worker
# (PYTEST_XDIST_WORKER=gwN of PYTEST_XDIST_WORKER_COUNT) has its own slice of them, so two
# tests that run at once never share a domain; the start within the slice varies with the pid,
# so two runs side by side are unlikely to meet either.
_WORKER = int(os.environ.get('PYTEST_XDIST_WORKER', 'gw0').lstrip('gw') or 0)
_WORKERS = max(1, int(os.environ.get('PYTEST_XDIST_WORKER_COUNT', '1')))
_SLICE = 100 // _WORKERS
_domains = itertools.count((os.getpid() * 7) % _SLICE)


# hot_path of every controller Procs starts (None: the node's default); the ``hot_path``
# fixture of test/ros/conftest.py sets it for the tests that run on both paths
HOT_PATH: str | None = None
# hot_path of every plant Procs starts (None: the node's default, or what the test passes);
# the ``plant_hot_path`` fixture of test/ros/conftest.py sets it
PLANT_HOT_PATH: str | None = None


def require_install() -> None:
    missing = [e for e in EXECUTABLES if not (LIB / e).is_file()]
    assert not missing, (f'{missing} not installed under {LIB} (found through '
                         f'{INSTALL_FOUND_BY}): build first (./run-tests does it, or colcon '
                         'build and source install/setup.bash)')


def site_packages() -> Path:
    v = f'python{sys.version_info.major}.{sys.version_info.minor}'
    return INSTALL / 'lib' / v / 'site-packages'


def new_domain() -> int:
    return 100 + _WORKER * _SLICE + next(_domains) % _SLICE


def ros_env(tmp_path: Path, domain: int) -> dict:
    env = dict(os.environ)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env['ROS_DOMAIN_ID'] = str(domain)
    env['ROS_LOG_DIR'] = str(tmp_path / 'roslog')
    env['PYTHONPATH'] = os.pathsep.join([str(site_packages()), env.get('PYTHONPATH', '')])
    prefix = [str(INSTALL), sys.prefix]
    env['AMENT_PREFIX_PATH'] = os.pathsep.join(prefix + [env.get('AMENT_PREFIX_PATH', '')])
    env['PYTHONUNBUFFERED'] = '1'
    return env


class Procs:
    """Started processes; ``stop_all`` ends every one of them, by process group."""

    def __init__(self, tmp_path: Path, domain: int) -> None:
        self.tmp = tmp_path
        self.env = ros_env(tmp_path, domain)
        self.domain = domain
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str, exe: str, *args: str, **kw) -> subprocess.Popen:
        require_install()
        if exe == 'controller' and HOT_PATH:     # the ``hot_path`` fixture (ros/conftest.py)
            args = (*args, '--ros-args', '-p', f'hot_path:={HOT_PATH}')
        if exe == 'plant' and PLANT_HOT_PATH:    # the ``plant_hot_path`` fixture
            args = (*args, '--ros-args', '-p', f'hot_path:={PLANT_HOT_PATH}')
        log = open(self.tmp / f'{name}.log', 'w')
        p = subprocess.Popen([str(LIB / exe), *args], stdout=log, stderr=subprocess.STDOUT,
                             env=self.env, start_new_session=True, **kw)
        self.procs[name] = p
        return p

    def log(self, name: str) -> str:
        return (self.tmp / f'{name}.log').read_text()

    def stop(self, name: str, timeout: float = 15.0) -> int:
        p = self.procs[name]
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGINT)
            try:
                p.wait(timeout)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(5)
        return p.returncode

    def wait(self, name: str, timeout: float) -> int:
        return self.procs[name].wait(timeout)

    def stop_all(self) -> None:
        for name in reversed(list(self.procs)):
            self.stop(name)


def plant_summary(log: str) -> dict:
    lines = [ln for ln in log.splitlines() if ln.startswith('plant summary: ')]
    assert lines, f'no summary in the plant log:\n{log[-2000:]}'
    return json.loads(lines[-1][len('plant summary: '):])


def spin_until(executor, pred, timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < end, f'timed out after {timeout} s waiting for {what}'
        executor.spin_once(timeout_sec=0.02)


def call_service(executor, client, request, timeout: float = 30.0, attempts: int = 5):
    """Call a service, sending the request again when no reply came in time.

    Right after discovery a reply can be lost while the client's response reader is not yet
    matched (a known DDS race: service_is_ready() only covers the request side). Every
    service used with this helper is idempotent.
    """
    spin_until(executor, client.service_is_ready, timeout, 'the service')
    for _ in range(attempts):
        fut = client.call_async(request)
        end = time.monotonic() + timeout / attempts
        while not fut.done() and time.monotonic() < end:
            executor.spin_once(timeout_sec=0.02)
        if fut.done():
            return fut.result()
        client.remove_pending_request(fut)
    raise AssertionError(f'no reply from {client.srv_name} after {attempts} attempts')


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie still answers kill(0); read its state
    try:
        state = Path(f'/proc/{pid}/stat').read_text().split(')')[-1].split()[0]
    except OSError:
        return False
    return state != 'Z'
