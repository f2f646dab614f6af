"""Shared fixtures. DDS stays on loopback in every test (docs/ros-install.md).

The rooms: ``test/unit`` (no ROS, mirrors the package; ``pytest test/unit`` in about a
minute), ``test/integration`` (closed-loop runs, studies, whole bags and the offline
commands; no ROS), ``test/ros`` (real rclpy nodes over DDS on localhost) and ``test/e2e``
(whole runs through the installed nodes and commands). Every test of ``test/unit`` is marked
``numeric``, and so are the integration tests that compare computed floats with constants or
with the numpy path (``@pytest.mark.numeric``): those are the tests ``.ci/run`` runs again
under ``NPY_DISABLE_CPU_FEATURES`` (test/unit/test_cpu.py).
"""

import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
for p in (str(ROOT), str(ROOT / 'test')):
    if p not in sys.path:
        sys.path.insert(0, p)

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'

# property tests: the same examples on every run (reproducible in CI), no too_slow health
# check and no per-example deadline (a loaded 2-core machine is slow, not wrong: the first
# example of test_live_channels once took 374 ms, over hypothesis's 200 ms, and failed as
# "flaky"); a test's own @settings still apply
from hypothesis import HealthCheck, settings  # noqa: E402

settings.register_profile('ibnlf', derandomize=True, deadline=None,
                          suppress_health_check=[HealthCheck.too_slow])
settings.load_profile('ibnlf')


@pytest.fixture(scope='session')
def paper():
    from ibnlf_ros.scenario import load_scenario
    return load_scenario('paper')


@pytest.fixture(scope='session')
def tuned():
    from ibnlf_ros.scenario import load_scenario
    return load_scenario('tuned')


class RosHandle:
    def __init__(self, context, node, executor, domain):
        self.context, self.node, self.executor, self.domain = context, node, executor, domain


@pytest.fixture
def ros(tmp_path):
    """An in-process rclpy context on its own domain, with a test node and an executor."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rosutil import new_domain

    os.environ['ROS_LOG_DIR'] = str(tmp_path / 'roslog-test')
    domain = new_domain()
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain)
    node = rclpy.create_node('ibnlf_test', context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    try:
        yield RosHandle(ctx, node, ex, domain)
    finally:
        ex.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)


@pytest.fixture(scope='session')
def demo_bag(tmp_path_factory):
    """A 1 s `paper` demo run through the real nodes; its bag (shared by play and replay)."""
    import subprocess

    from rosutil import LIB, Procs, new_domain, require_install
    require_install()
    tmp = tmp_path_factory.mktemp('demo')
    env = Procs(tmp, new_domain()).env
    r = subprocess.run([str(LIB / 'demo'), '--scenario', 'paper', '--out', str(tmp / 'run'),
                        '--duration', '1'], env=env, capture_output=True, text=True,
                       timeout=600, start_new_session=True)
    assert r.returncode == 0, r.stdout + r.stderr
    return tmp / 'run' / 'bag'


NUMERIC_ROOMS = ('unit',)


def pytest_collection_modifyitems(config, items):
    """``numeric``: every test of test/unit (floating-point results compared with
    tolerances, no ROS), beside the tests marked so by hand."""
    for item in items:
        rel = Path(str(item.path)).resolve().relative_to(ROOT / 'test')
        if rel.parts and rel.parts[0] in NUMERIC_ROOMS:
            item.add_marker(pytest.mark.numeric)
