"""The package in an ordinary colcon workspace, and package.xml for a real Jazzy install
(issue 14, docs/history.md): ``colcon build`` then ``colcon test`` with the package under ``src/``,
the tests finding the installed package through the environment colcon gives them; every rosdep key
of package.xml one that ros/rosdistro has."""

import os
import re
import shutil
import subprocess
import sys

import pytest
import rosutil
from repo import ROOT

# keys checked in ros/rosdistro rosdep/{base,python}.yaml (August 2026), and ROS packages of
# Jazzy; python3-mcap-pip, python3-mcap-ros2-support-pip and python3-mpmath do not exist
ROSDEP_KEYS = {'python3-numpy', 'python3-yaml', 'python3-matplotlib', 'python3-rosbags-pip',
               'mcap-ros2-support', 'python3-pytest', 'python3-hypothesis', 'python3-sympy'}
ROS_PACKAGES = {'rclpy', 'builtin_interfaces', 'rcl_interfaces', 'lifecycle_msgs', 'std_msgs',
                'std_srvs', 'sensor_msgs', 'geometry_msgs', 'trajectory_msgs',
                'diagnostic_msgs', 'rosgraph_msgs', 'ament_index_python', 'launch',
                'launch_ros', 'visualization_msgs', 'pinocchio', 'example-robot-data', 'rcl'}
MISSING_KEYS = {'python3-mcap-pip', 'python3-mcap-ros2-support-pip', 'python3-mpmath'}
# what `colcon test` runs in the workspace: quick, and it needs the installed package
SUBSET = 'found_through_the_environment or ament_index_finds or answer_help'


def test_package_xml_names_only_keys_that_rosdep_resolves():
    from catkin_pkg.package import parse_package
    pkg = parse_package(str(ROOT / 'package.xml'))
    pkg.validate()
    deps = {d.name for d in (*pkg.exec_depends, *pkg.test_depends, *pkg.build_depends,
                             *pkg.buildtool_depends, *pkg.build_export_depends)}
    assert not deps & MISSING_KEYS, f'keys rosdep cannot resolve: {sorted(deps & MISSING_KEYS)}'
    unknown = deps - ROSDEP_KEYS - ROS_PACKAGES
    assert not unknown, f'keys not checked against rosdistro: {sorted(unknown)}'
    # what the code imports is declared: mcap comes with mcap-ros2-support
    assert {'python3-rosbags-pip', 'mcap-ros2-support', 'launch_ros'} <= deps


def test_installed_package_is_found_through_the_environment():
    """``colcon test`` and ``source install/setup.bash`` put the package on
    AMENT_PREFIX_PATH: the tests use that one, not a path of this checkout. The workspace
    test below sets IBNLF_EXPECT_PREFIX to the prefix its build installed to."""
    if rosutil.INSTALL_FOUND_BY != 'AMENT_PREFIX_PATH':
        pytest.skip('ibnlf_ros is not on AMENT_PREFIX_PATH here (nothing sourced): '
                    f'using {rosutil.INSTALL}')
    prefixes = [os.path.realpath(p) for p in os.environ['AMENT_PREFIX_PATH'].split(os.pathsep)
                if p]
    assert os.path.realpath(rosutil.INSTALL) in prefixes
    expected = os.environ.get('IBNLF_EXPECT_PREFIX')
    if expected:
        assert os.path.realpath(rosutil.INSTALL) == os.path.realpath(expected)
        assert os.path.realpath(rosutil.LIB / 'play').startswith(os.path.realpath(expected))


def _package_files() -> list[str]:
    """The package's files as a clean clone would have them (tracked and new, not ignored)."""
    if shutil.which('git') and (ROOT / '.git').exists():
        r = subprocess.run(['git', 'ls-files', '--cached', '--others', '--exclude-standard',
                            '-z'], cwd=ROOT, capture_output=True, check=True)
        return [f for f in r.stdout.decode().split('\0') if f and (ROOT / f).is_file()]
    skip = {'.git', '.venv', 'build', 'install', 'log'}
    return [str(p.relative_to(ROOT)) for p in ROOT.rglob('*')
            if p.is_file() and not skip & set(p.relative_to(ROOT).parts)]


@pytest.mark.ros
@pytest.mark.slow
def test_colcon_build_and_test_in_a_workspace(tmp_path):
    """src/ibnlf_ros (a copy), ``colcon build``, ``colcon test --packages-select ibnlf_ros``
    running a subset (``--pytest-args -k``): it passes against the workspace's own install,
    in an environment where this checkout's install/ is nowhere on a path."""
    colcon = shutil.which('colcon')
    if colcon is None:
        pytest.skip('colcon is not installed (pip install colcon-common-extensions)')
    ws = tmp_path / 'ws'
    src = ws / 'src' / 'ibnlf_ros'
    for rel in _package_files():
        (src / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / rel, src / rel)
    checkout_install = str(ROOT / 'install')
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(('COLCON', 'AMENT', 'PYTEST')) and k != 'PYTHONPATH'}
    env['PATH'] = os.pathsep.join(p for p in env.get('PATH', '').split(os.pathsep)
                                  if not p.startswith(checkout_install))
    env['AMENT_PREFIX_PATH'] = sys.prefix          # the message packages of the venv
    env.update(ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', ROS_LOG_DIR=str(tmp_path / 'roslog'),
               ROS_DOMAIN_ID=str(rosutil.new_domain()),
               IBNLF_EXPECT_PREFIX=str(ws / 'install' / 'ibnlf_ros'))
    build = subprocess.run([colcon, 'build', '--packages-select', 'ibnlf_ros'], cwd=ws,
                           env=env, capture_output=True, text=True, timeout=600)
    assert build.returncode == 0, build.stdout[-3000:] + build.stderr[-3000:]
    assert (ws / 'install' / 'ibnlf_ros' / 'lib' / 'ibnlf_ros' / 'play').is_file()
    test = subprocess.run([colcon, 'test', '--packages-select', 'ibnlf_ros',
                           '--return-code-on-test-failure', '--event-handlers',
                           'console_direct+', '--pytest-args', '-k', SUBSET], cwd=ws,
                          env=env, capture_output=True, text=True, timeout=600)
    out = test.stdout + test.stderr
    assert test.returncode == 0, out[-5000:]
    assert checkout_install not in out
    ran = re.search(r'=+ (\d+) passed, \d+ deselected in', out)
    # the subset ran (this file's, test_ros_package's and test_play's), nothing skipped
    assert ran and int(ran.group(1)) >= 3 and 'skipped' not in out, out[-3000:]
