"""The core stays free of ROS, and the controller never sees the dynamics (docs/architecture.md,
layers)."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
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


def test_nothing_in_ibnlf_ros_reads_the_plant_dynamics():
    for f in sorted((ROOT / 'ibnlf_ros').rglob('*.py')):
        for mod in _imports(f):
            assert not mod.startswith('sim_plant.dynamics'), f'{f} imports {mod}'
