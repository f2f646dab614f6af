"""The core stays free of ROS, and the controller never sees the dynamics (docs/architecture.md,
layers)."""

import ast
from pathlib import Path

from repo import ROOT

FORBIDDEN_IN_CORE = ('rclpy', 'rosidl', 'sensor_msgs', 'std_msgs', 'geometry_msgs',
                     'trajectory_msgs', 'diagnostic_msgs', 'builtin_interfaces', 'sim_plant',
                     'rosbags', 'mcap', 'matplotlib', 'ament_index_python')


def _imports(path: Path):
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            yield from (a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            yield node.module


def test_core_imports_no_ros_and_no_plant():
    files = sorted((ROOT / 'ibnlf_ros' / 'core').glob('*.py'))
    assert files, 'the core package is missing'
    for f in files:
        for mod in _imports(f):
            top = mod.split('.')[0]
            assert top not in FORBIDDEN_IN_CORE, f'{f.name} imports {mod}'


def test_nothing_on_the_controller_side_reads_the_plant_dynamics():
    """Only the offline room (``ibnlf_ros/offline``: the simulator, which runs the plant as
    the plant node does) may import the plant's dynamics; the controller's side never."""
    offline = ROOT / 'ibnlf_ros' / 'offline'
    checked = 0
    for f in sorted((ROOT / 'ibnlf_ros').rglob('*.py')):
        if offline in f.parents:
            continue
        checked += 1
        for mod in _imports(f):
            assert not mod.startswith('sim_plant.dynamics'), f'{f} imports {mod}'
    assert checked > 20
