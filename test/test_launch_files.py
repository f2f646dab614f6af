"""The launch files, without ros2launch (not installable here: docs/ros-install.md).

``launch`` and ``launch_ros`` are replaced by stand-ins with the same module paths and
names of the documented Jazzy API, which record what the files ask for. This checks what
can go wrong in a launch file short of running it: a misnamed API, an executable or
parameter that does not exist, arguments that are not the documented ones, and what each
node is given. The real ``ros2 launch`` runs the same files unchanged.
"""

import importlib.util
import sys
import types
from pathlib import Path

import pytest
import yaml

from ibnlf_ros.params.controller import CONTROLLER_SCHEMA

ROOT = Path(__file__).resolve().parents[1]


class _Rec:
    def __init__(self, *args, **kwargs):
        self.args, self.kwargs = args, kwargs


class LaunchConfiguration(_Rec):
    values: dict = {}

    def perform(self, context):
        return context.launch_configurations[self.args[0]]


def _stub_modules(monkeypatch):
    mods = {
        'launch': dict(LaunchDescription=_Rec),
        'launch.actions': {n: type(n, (_Rec,), {}) for n in (
            'DeclareLaunchArgument', 'OpaqueFunction', 'RegisterEventHandler', 'EmitEvent')},
        'launch.event_handlers': dict(OnProcessExit=type('OnProcessExit', (_Rec,), {})),
        'launch.events': dict(Shutdown=type('Shutdown', (_Rec,), {})),
        'launch.substitutions': dict(LaunchConfiguration=LaunchConfiguration),
        'launch_ros': {},
        'launch_ros.actions': dict(Node=type('Node', (_Rec,), {})),
    }
    for name, attrs in mods.items():
        m = types.ModuleType(name)
        for k, v in attrs.items():
            setattr(m, k, v)
        monkeypatch.setitem(sys.modules, name, m)


def _load(monkeypatch, name):
    _stub_modules(monkeypatch)
    spec = importlib.util.spec_from_file_location(name.replace('.', '_'), ROOT / 'launch' / name)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _run(mod, **args):
    desc = mod.generate_launch_description()
    entities = desc.args[0]
    declared = {e.args[0]: e.kwargs['default_value'] for e in entities
                if type(e).__name__ == 'DeclareLaunchArgument'}
    ctx = types.SimpleNamespace(launch_configurations={**declared, **args})
    out = []
    for e in entities:
        if type(e).__name__ == 'OpaqueFunction':
            out += e.kwargs['function'](ctx)
    return declared, out


def _executables():
    text = (ROOT / 'setup.py').read_text()
    return {line.split('=')[0].strip(" '") for line in text.splitlines()
            if ' = ibnlf_ros.' in line or ' = sim_plant.' in line}


def test_controller_launch_arguments_and_node(monkeypatch):
    mod = _load(monkeypatch, 'controller.launch.py')
    declared, out = _run(mod, namespace='arm', joints='[a, b, c]')
    assert set(declared) == {'params_file', 'namespace', 'joints', 'autostart'}
    (node,) = out
    kw = node.kwargs
    assert (kw['package'], kw['executable'], kw['name'], kw['namespace']) == \
        ('ibnlf_ros', 'controller', 'ibnlf_controller', 'arm')
    assert kw['executable'] in _executables()
    (params,) = kw['parameters']
    assert params['joints'] == ['a', 'b', 'c'] and params['autostart'] is True
    names = {s.name for s in CONTROLLER_SCHEMA}
    assert set(params) <= names and 'kc' in params and 'nn.nodes' in params


def test_controller_launch_takes_a_scenario_file_and_autostart_false(monkeypatch):
    mod = _load(monkeypatch, 'controller.launch.py')
    scenario = str(ROOT / 'config' / 'scenarios' / 'tuned.yaml')
    _, (node,) = _run(mod, params_file=scenario, autostart='false')
    (params,) = node.kwargs['parameters']
    want = yaml.safe_load(Path(scenario).read_text())['ibnlf_controller']['ros__parameters']
    assert params['kc'] == want['kc'] and params['nn.centers'] == want['nn']['centers']
    assert params['autostart'] is False and 'duration' not in params   # /** keys filtered


def test_demo_launch_arguments_nodes_and_shutdown(monkeypatch, tmp_path):
    mod = _load(monkeypatch, 'demo.launch.py')
    declared, out = _run(mod, scenario='tuned', duration='2.5', bag=str(tmp_path / 'b'))
    assert set(declared) == {'scenario', 'duration', 'bag'}
    nodes = [e for e in out if type(e).__name__ == 'Node']
    assert {n.kwargs['executable'] for n in nodes} == {'record', 'reference', 'controller',
                                                       'plant'} <= _executables()
    by = {n.kwargs['executable']: n.kwargs for n in nodes}
    assert by['record']['arguments'] == ['-o', str(tmp_path / 'b')]
    scenario, plant = by['plant']['parameters']
    assert Path(scenario).name == 'tuned.yaml' and Path(scenario).is_file()
    assert plant['duration'] == 2.5 and plant['mode'] == 'lockstep'
    assert by['controller']['parameters'][1]['lossless_outputs'] is True
    (handler,) = [e for e in out if type(e).__name__ == 'RegisterEventHandler']
    on_exit = handler.args[0]
    assert on_exit.kwargs['target_action'].kwargs['executable'] == 'plant'


def test_demo_launch_refuses_an_unknown_scenario(monkeypatch):
    mod = _load(monkeypatch, 'demo.launch.py')
    with pytest.raises(RuntimeError, match="scenario 'nope' not found"):
        _run(mod, scenario='nope')


def test_launch_files_are_installed():
    text = (ROOT / 'setup.py').read_text()
    assert "'share/' + package_name + '/launch'" in text and "glob('launch/*.launch.py')" in text
