"""Launch the paper's scenario through the real nodes: recorder, reference, controller and a
lockstep plant, ending when the plant has run the scenario's duration.

    ros2 launch ibnlf_ros demo.launch.py scenario:=tuned duration:=5.0 bag:=/tmp/tuned-bag
    ros2 run ibnlf_ros analyze /tmp/tuned-bag --out /tmp/tuned-report

Arguments:
- ``scenario``: ``paper``, ``tuned``, ``panda``, or a scenario YAML path (default ``paper``);
- ``duration``: sim time to run [s] (default: the scenario's);
- ``bag``: the rosbag2 directory to record (default ``results/<scenario>-<time>/bag``; it
  must not exist).

This is the ROS-native form of ``ros2 run ibnlf_ros demo``, which also waits for every
node, shows progress, checks the bag against the plant and writes the report. Here the
plant waits for its two subscribers (controller and recorder) and 2 s more, so that the
recorder has matched every topic before the first state; when the plant exits, launch
shuts everything down (the recorder closes the bag on SIGINT).
"""

import time
from pathlib import Path

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, EmitEvent, OpaqueFunction, RegisterEventHandler
from launch.event_handlers import OnProcessExit
from launch.events import Shutdown
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def _scenario_file(name: str) -> Path:
    if name.endswith(('.yaml', '.yml')) or '/' in name:
        return Path(name).resolve()
    share = Path(get_package_share_directory('ibnlf_ros'))
    return share / 'config' / 'scenarios' / f'{name}.yaml'


def _nodes(context):
    get = lambda name: LaunchConfiguration(name).perform(context)  # noqa: E731
    scenario = _scenario_file(get('scenario'))
    if not scenario.is_file():
        raise RuntimeError(f'demo.launch.py: scenario {get("scenario")!r} not found: expected '
                           f'paper, tuned or a YAML path, looked at {scenario}')
    bag = get('bag') or str(Path('results') / f'{scenario.stem}-{time.strftime("%Y%m%d-%H%M%S")}'
                            / 'bag')
    run = {'duration': float(get('duration'))} if get('duration') else {}
    # hot_path (controller and plant): empty keeps the scenario's, else the nodes' default
    hot = {'hot_path': get('hot_path')} if get('hot_path') else {}
    # Each node gets the scenario file by path (--params-file), then its overrides as a dict
    # (launch_ros keys that one by the node's name). Not the package's defaults files before
    # it: rclpy applies every /** value before every node-specific one, so config/plant.yaml's
    # plant: duration would beat the scenario's /**: duration (the nodes declare the same
    # defaults from their schemas anyway).
    plant = Node(package='ibnlf_ros', executable='plant', name='plant', output='screen',
                 parameters=[str(scenario), {**run, **hot, 'mode': 'lockstep',
                                             'wait_for_subscribers': 2, 'start_delay': 2.0}])
    return [
        Node(package='ibnlf_ros', executable='record', name='recorder', output='screen',
             arguments=['-o', bag]),
        Node(package='ibnlf_ros', executable='reference', name='reference', output='screen',
             parameters=[str(scenario), run]),
        Node(package='ibnlf_ros', executable='controller', name='ibnlf_controller',
             output='screen', parameters=[str(scenario), {
                 'state_decimation': 1, 'state_timeout': 5.0, 'lossless_outputs': True,
                 'state_vector_topics': get('state_vector_topics').lower() == 'true',
                 **hot}]),
        plant,
        RegisterEventHandler(OnProcessExit(target_action=plant, on_exit=[
            EmitEvent(event=Shutdown(reason='the plant finished the scenario'))])),
    ]


def generate_launch_description() -> LaunchDescription:
    return LaunchDescription([
        DeclareLaunchArgument('scenario', default_value='paper',
                              description='paper, tuned, or a scenario YAML path'),
        DeclareLaunchArgument('duration', default_value='',
                              description="sim time to run [s]; empty: the scenario's"),
        DeclareLaunchArgument('bag', default_value='',
                              description='rosbag2 directory to create'),
        DeclareLaunchArgument('state_vector_topics', default_value='false',
                              description='true: the controller also publishes the eight '
                              'older Vector3Stamped state topics'),
        DeclareLaunchArgument('hot_path', default_value='', choices=['', 'python',
                                                                     'compiled', 'auto'],
                              description='the 1 kHz paths of the controller and the plant: '
                              "python, compiled or auto; empty: the scenario's, else auto"),
        OpaqueFunction(function=_nodes),
    ])
