"""Launch the iBLF-NN controller alone, in front of a real arm or any simulator.

    ros2 launch ibnlf_ros controller.launch.py params_file:=my_arm.yaml namespace:=arm \
        joints:="[shoulder, elbow, slide]"

Arguments:
- ``params_file``: a parameters file with an ``ibnlf_controller`` (or ``/**``) section
  (default: the package's config/ibnlf_controller.yaml, every default), handed to the node
  as it is (``--params-file``);
- ``namespace``: the controller's namespace (default: none). The ``ibnlf_controller``
  section of the file is applied whatever the namespace, so one file serves every arm (in a
  namespace the node gets a copy of the file with that section keyed by its full name);
- ``joints``: the joint names, as a YAML list (default: the file's, or joint1..3);
- ``autostart``: configure and activate at once (default true); false leaves the managed
  node unconfigured for ``ros2 lifecycle set``.

The node is ``ibnlf_controller``: it subscribes /joint_states and ~/reference, and publishes
/effort_controller/commands, the effort interface of ros2_control's
forward_command_controller. Remap those with ros2 launch's usual ``remappings`` if needed.
"""

import re
import tempfile
from pathlib import Path

import yaml
from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

NODE = 'ibnlf_controller'
# a top-level key naming the node without its namespace: ibnlf_controller, /ibnlf_controller
_BARE_KEY = re.compile(rf'^([\'"]?)/?{NODE}\1[ \t]*:', re.MULTILINE)


def _for_namespace(path: str, namespace: str) -> str:
    """The parameters file to pass for the node in ``namespace``: ``path`` itself, or a copy
    whose ``ibnlf_controller`` section is keyed by the node's full name.

    rcl applies a section keyed ``ibnlf_controller`` to ``/ibnlf_controller`` only, so in a
    namespace the file would be ignored without a word. The copy changes that one key line
    and nothing else: the values stay the file's, read by rcl as the user wrote them."""
    ns = namespace.strip('/')
    if not ns:
        return path
    text = Path(path).read_text()
    data = yaml.safe_load(text) or {}
    if not isinstance(data, dict) or not any(k in data for k in (NODE, '/' + NODE)):
        return path
    fqn = f'/{ns}/{NODE}'
    text, n = _BARE_KEY.subn(f'{fqn}:', text)
    if n == 0:
        raise RuntimeError(f'controller.launch.py: cannot key the {NODE} section of {path} by '
                           f'{fqn} for namespace {namespace!r}; expected "{NODE}:" at the start '
                           f'of a line, or write the section as "{fqn}:" or "/**:"')
    with tempfile.NamedTemporaryFile('w', prefix=f'{NODE}_', suffix='.yaml',
                                     delete=False) as f:
        f.write(text)
    return f.name


def _controller(context):
    get = lambda name: LaunchConfiguration(name).perform(context)  # noqa: E731
    # the user's file, or the package's defaults (never both: rcl applies every /** value
    # before every node-specific one, so the defaults' section would beat a user's /**)
    share = Path(get_package_share_directory('ibnlf_ros'))
    path = get('params_file') or str(share / 'config' / f'{NODE}.yaml')
    if not Path(path).is_file():             # launch_ros would only warn and skip it
        raise RuntimeError(f'controller.launch.py: params_file {path!r} not found: expected a '
                           f'parameters file with an {NODE} or /** section')
    overrides = {'autostart': yaml.safe_load(get('autostart')) is not False}
    if get('joints'):
        overrides['joints'] = [str(j) for j in yaml.safe_load(get('joints'))]
    return [Node(package='ibnlf_ros', executable='controller', name=NODE,
                 namespace=get('namespace'),
                 parameters=[_for_namespace(path, get('namespace')), overrides],
                 output='screen', emulate_tty=True)]


def generate_launch_description() -> LaunchDescription:
    return LaunchDescription([
        DeclareLaunchArgument('params_file', default_value='',
                              description='parameters file with an ibnlf_controller section'),
        DeclareLaunchArgument('namespace', default_value='',
                              description='namespace of the controller node'),
        DeclareLaunchArgument('joints', default_value='',
                              description='joint names as a YAML list, e.g. "[j1, j2, j3]"'),
        DeclareLaunchArgument('autostart', default_value='true',
                              description='configure and activate at start-up'),
        OpaqueFunction(function=_controller),
    ])
