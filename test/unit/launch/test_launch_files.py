"""The launch files, without ros2launch (not installable here: docs/ros-install.md).

``launch`` and ``launch_ros`` are replaced by stand-ins with the same module paths and
names of the documented Jazzy API, which record what the files ask for. This checks what
can go wrong in a launch file short of running it: a misnamed API, an executable or
parameter that does not exist, arguments that are not the documented ones, and what each
node is given. The real ``ros2 launch`` runs the same files unchanged.

Parameters go to a node as Jazzy's ``Node(parameters=[...])`` takes them: files by path
(launch_ros hands each to the node as ``--params-file``) and dicts (launch_ros writes each to
a file keyed by the node's full name, or ``/**`` when the node has no namespace). ``_applied``
then reads them as rcl and rclpy do: a section applies when its key, with a leading ``/``,
is ``/**`` or the node's full name; every ``/**`` value first, then the node's own (later
files win within each). The package share is a stand-in install prefix laid out by
setup.py's ``data_files``, found through the real ``ament_index_python``.
"""

import ast
import glob
import importlib.util
import shutil
import sys
import tempfile
import types
from pathlib import Path

import pytest
import yaml
from repo import ROOT

from ibnlf_ros.params.controller import CONTROLLER_SCHEMA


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


@pytest.fixture(autouse=True)
def install(tmp_path, monkeypatch):
    """A stand-in install prefix: the data files of setup.py where colcon puts them."""
    prefix = tmp_path / 'install'
    tree = ast.parse((ROOT / 'setup.py').read_text())
    (files,) = [k.value for n in ast.walk(tree) if isinstance(n, ast.Call)
                for k in n.keywords if k.arg == 'data_files']
    env = {'package_name': 'ibnlf_ros',
           'glob': lambda pattern: sorted(glob.glob(pattern, root_dir=ROOT))}
    for dest, srcs in eval(compile(ast.Expression(files), 'setup.py', 'eval'), env):
        (prefix / dest).mkdir(parents=True, exist_ok=True)
        for src in srcs:
            shutil.copy(ROOT / src, prefix / dest)
    monkeypatch.setenv('AMENT_PREFIX_PATH', str(prefix))
    monkeypatch.setattr(tempfile, 'tempdir', str(tmp_path))    # the launch files' copies
    return prefix / 'share' / 'ibnlf_ros'


def _flatten(tree: dict, prefix: str = '') -> dict:
    out = {}
    for key, value in tree.items():
        if isinstance(value, dict):
            out.update(_flatten(value, f'{prefix}{key}.'))
        else:
            out[prefix + key] = value
    return out


def _applied(node) -> dict:
    """The parameters the node starts with, from what it was given (see the docstring)."""
    kw = node.kwargs
    ns = kw.get('namespace')
    fqn = '/' + '/'.join(p for p in ((ns or '').strip('/'), kw['name']) if p)
    by_key: dict = {}
    for item in kw['parameters']:
        if isinstance(item, dict):
            doc = {fqn if ns is not None else '/**': {'ros__parameters': item}}
        else:
            assert isinstance(item, (str, Path)), f'not a path nor a dict: {item!r}'
            assert Path(item).is_file(), f'parameters file {item} does not exist'
            doc = yaml.safe_load(Path(item).read_text()) or {}
        for key, section in doc.items():
            key = key if key.startswith('/') else '/' + key
            by_key.setdefault(key, {}).update(_flatten(section.get('ros__parameters', {})))
    return {**by_key.get('/**', {}), **by_key.get(fqn, {})}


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


NAMES = {s.name for s in CONTROLLER_SCHEMA}


def _section(path, key='ibnlf_controller'):
    return _flatten(yaml.safe_load(Path(path).read_text())[key]['ros__parameters'])


def test_controller_launch_arguments_and_node(monkeypatch, install):
    mod = _load(monkeypatch, 'controller.launch.py')
    declared, out = _run(mod, joints='[a, b, c]')
    assert set(declared) == {'params_file', 'namespace', 'joints', 'autostart'}
    (node,) = out
    kw = node.kwargs
    assert (kw['package'], kw['executable'], kw['name'], kw['namespace']) == \
        ('ibnlf_ros', 'controller', 'ibnlf_controller', '')
    assert kw['executable'] in _executables()
    # the package's defaults file, by path, as installed; then the launch arguments
    defaults, overrides = kw['parameters']
    assert defaults == str(install / 'config' / 'ibnlf_controller.yaml')
    assert overrides == {'autostart': True, 'joints': ['a', 'b', 'c']}
    params = _applied(node)
    assert params == {**_section(defaults), **overrides}
    assert set(params) <= NAMES and 'kc' in params and 'nn.nodes' in params


def test_controller_launch_takes_a_scenario_file_and_autostart_false(monkeypatch):
    mod = _load(monkeypatch, 'controller.launch.py')
    scenario = str(ROOT / 'config' / 'scenarios' / 'tuned.yaml')
    _, (node,) = _run(mod, params_file=scenario, autostart='false')
    assert node.kwargs['parameters'] == [scenario, {'autostart': False}]   # the file itself
    params = _applied(node)
    want = _section(scenario)
    assert params['kc'] == want['kc'] and params['nn.centers'] == want['nn.centers']
    assert params['autostart'] is False
    # what else reaches the node is the file's /** section, which it does not declare
    star = _section(scenario, '/**')
    assert set(params) - NAMES == set(star) - NAMES == {'scenario', 'duration'}


def test_controller_launch_in_a_namespace_still_applies_the_files_section(monkeypatch,
                                                                          install):
    """rcl applies an ``ibnlf_controller`` section to /ibnlf_controller only: in a namespace
    the node gets a copy keyed by its full name, identical but for that key line."""
    mod = _load(monkeypatch, 'controller.launch.py')
    scenario = ROOT / 'config' / 'scenarios' / 'tuned.yaml'
    for params_file, source in (('', install / 'config' / 'ibnlf_controller.yaml'),
                                (str(scenario), scenario)):
        _, (node,) = _run(mod, params_file=params_file, namespace='arm', joints='[a, b, c]')
        assert node.kwargs['namespace'] == 'arm'
        copy, overrides = node.kwargs['parameters']
        assert Path(copy) != source and Path(copy).parent == install.parents[2]
        old, new = source.read_text().splitlines(), Path(copy).read_text().splitlines()
        assert [(a, b) for a, b in zip(old, new) if a != b] == \
            [('ibnlf_controller:', '/arm/ibnlf_controller:')] and len(old) == len(new)
        params, section = _applied(node), _section(source)
        assert params['joints'] == ['a', 'b', 'c'] and 'kc' in section
        assert {k: v for k, v in params.items() if k in section and k != 'joints'} == \
            {k: v for k, v in section.items() if k != 'joints'}
    # a file without a bare section (only /**, or keyed by the full name) goes as it is
    only_star = install.parents[2] / 'star.yaml'
    only_star.write_text('/**:\n  ros__parameters:\n    kc: [0.3, 1.0, 1.0]\n')
    _, (node,) = _run(mod, params_file=str(only_star), namespace='/arm')
    assert node.kwargs['parameters'][0] == str(only_star)
    assert _applied(node)['kc'] == [0.3, 1.0, 1.0]


def test_controller_launch_refuses_a_missing_params_file(monkeypatch, tmp_path):
    mod = _load(monkeypatch, 'controller.launch.py')
    with pytest.raises(RuntimeError, match="params_file '.*nope.yaml' not found"):
        _run(mod, params_file=str(tmp_path / 'nope.yaml'))


def test_demo_launch_arguments_nodes_and_shutdown(monkeypatch, tmp_path, install):
    mod = _load(monkeypatch, 'demo.launch.py')
    declared, out = _run(mod, scenario='tuned', duration='2.5', bag=str(tmp_path / 'b'))
    assert set(declared) == {'scenario', 'duration', 'bag', 'state_vector_topics', 'hot_path'}
    nodes = [e for e in out if type(e).__name__ == 'Node']
    assert {n.kwargs['executable'] for n in nodes} == {'record', 'reference', 'controller',
                                                       'plant'} <= _executables()
    by = {n.kwargs['executable']: n.kwargs for n in nodes}
    assert by['record']['arguments'] == ['-o', str(tmp_path / 'b')]
    scenario, plant = by['plant']['parameters']
    assert scenario == str(install / 'config' / 'scenarios' / 'tuned.yaml')   # by path
    assert plant['duration'] == 2.5 and plant['mode'] == 'lockstep'
    for name in ('plant', 'reference', 'controller'):
        assert by[name]['parameters'][0] == scenario
    assert by['controller']['parameters'][1]['lossless_outputs'] is True
    # one state message a sample; the older Vector3Stamped topics on request
    assert by['controller']['parameters'][1]['state_vector_topics'] is False
    _, both = _run(mod, scenario='tuned', state_vector_topics='true')
    (ctrl,) = [e for e in both if e.kwargs.get('executable') == 'controller']
    assert ctrl.kwargs['parameters'][1]['state_vector_topics'] is True
    # hot_path: unset, the nodes' own; set, both the controller's and the plant's
    assert 'hot_path' not in by['controller']['parameters'][1]
    assert 'hot_path' not in by['plant']['parameters'][1]
    _, py = _run(mod, scenario='tuned', hot_path='python')
    hot = {e.kwargs['executable']: e.kwargs['parameters'][1] for e in py
           if type(e).__name__ == 'Node' and e.kwargs['executable'] in ('controller', 'plant')}
    assert hot['controller']['hot_path'] == hot['plant']['hot_path'] == 'python'
    nodes_by = {n.kwargs['executable']: n for n in nodes}
    tuned = yaml.safe_load(Path(scenario).read_text())
    assert _applied(nodes_by['plant'])['duration'] == 2.5        # the argument beats /**
    assert _applied(nodes_by['reference'])['duration'] == 2.5
    controller = _applied(nodes_by['controller'])
    assert controller['kc'] == tuned['ibnlf_controller']['ros__parameters']['kc']
    # without the argument, the scenario's own /** duration
    _, out = _run(mod, scenario='tuned')
    (plant,) = [e for e in out if e.kwargs.get('executable') == 'plant']
    assert _applied(plant)['duration'] == tuned['/**']['ros__parameters']['duration']
    assert _applied(plant)['mode'] == 'lockstep'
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
