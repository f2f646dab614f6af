"""What `ros2 run ibnlf_ros <exe>` relies on, checked after colcon build (ros2cli is not
installable here): the ament index entry, and lib/ibnlf_ros/<exe> executable and working."""

import os
import subprocess

import pytest
from rosutil import EXECUTABLES, INSTALL, LIB, Procs, call_service, new_domain, require_install

pytestmark = pytest.mark.ros


def test_ament_index_finds_the_package_and_its_executables(tmp_path):
    require_install()
    env = Procs(tmp_path, new_domain()).env
    code = ('from ament_index_python.packages import get_package_prefix, '
            'get_package_share_directory; import os; '
            'p = get_package_prefix("ibnlf_ros"); print(p); '
            'print(get_package_share_directory("ibnlf_ros"))')
    out = subprocess.run(['python', '-c', code], env=env, capture_output=True, text=True,
                         timeout=60, check=True).stdout.split()
    assert os.path.realpath(out[0]) == os.path.realpath(INSTALL)
    assert os.path.isfile(os.path.join(out[1], 'config', 'scenarios', 'paper.yaml'))
    for layout in ('live.json', 'bag.json'):              # the Foxglove layouts
        assert os.path.isfile(os.path.join(out[1], 'config', 'foxglove', layout)), layout
    for exe in EXECUTABLES:
        path = LIB / exe
        assert path.is_file() and os.access(path, os.X_OK), path


def test_installed_executables_answer_help(tmp_path):
    env = Procs(tmp_path, new_domain()).env
    for exe in ('simulate', 'analyze', 'demo', 'record', 'montecarlo', 'safety', 'play',
                'replay', 'study', 'live'):
        r = subprocess.run([str(LIB / exe), '--help'], env=env, capture_output=True,
                           text=True, timeout=60)
        assert r.returncode == 0 and 'usage' in r.stdout, (exe, r.stderr)


def test_controller_started_with_ros_args_is_a_node_that_answers(tmp_path, ros):
    procs = Procs(tmp_path, ros.domain)
    procs.start('controller', 'controller', '--ros-args', '-p', 'kz:=[4.0, 4.0, 4.0]',
                '-p', 'state_timeout:=0.5')
    try:
        client = ros.node.create_client(
            __import__('rcl_interfaces.srv', fromlist=['GetParameters']).GetParameters,
            '/ibnlf_controller/get_parameters')
        from rcl_interfaces.srv import GetParameters
        vals = call_service(ros.executor, client,
                            GetParameters.Request(names=['kz', 'state_timeout'])).values
        assert list(vals[0].double_array_value) == [4.0, 4.0, 4.0]
        assert vals[1].double_value == 0.5
    finally:
        procs.stop_all()
    assert procs.procs['controller'].returncode == 0
