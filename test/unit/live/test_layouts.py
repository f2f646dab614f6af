"""The shipped Foxglove layouts (config/foxglove/): what ibnlf_ros/live/layouts.py
generates, every panel placed, and every plotted message path resolving to a field of a
channel that the live view advertises (live.json) or of a topic a demo bag records
(bag.json), checked on the ROS message classes themselves."""

import importlib
import json
import re

import pytest
from repo import ROOT

from ibnlf_ros.live import channels as C
from ibnlf_ros.live import layouts as L
from ibnlf_ros.state_layout import STATE_LABELS

CTRL = '/ibnlf_controller'
STATE = f'{CTRL}/controller_state'
ROS_TYPES = {f'{CTRL}/{t}': 'geometry_msgs/msg/Vector3Stamped' for t in C.STATE_TOPICS}
ROS_TYPES[STATE] = 'sensor_msgs/msg/JointState'
ROS_TYPES.update({(t if t.startswith('/') else f'{CTRL}/{t}'): ty for t, ty in C.FORWARDED})
BAG_TYPES = dict(ROS_TYPES, **{'/joint_states': 'sensor_msgs/msg/JointState',
                               '/effort_controller/commands': 'std_msgs/msg/Float64MultiArray'})
JSON_SCHEMAS = {'/live/bounds': C.BOUNDS_SCHEMA, '/live/parameter_changes': C.CHANGE_SCHEMA}


def _ros_class(typename: str):
    pkg, _, name = typename.replace('/msg/', '/').partition('/')
    return getattr(importlib.import_module(f'{pkg}.msg'), name)


def _resolve_ros(typename: str, fields: list[str]) -> str:
    """The type of ``fields`` (names, ``[i]`` indices) inside ``typename``."""
    t = typename
    for f in fields:
        if f.startswith('['):
            m = re.fullmatch(r'sequence<(.+?)(, \d+)?>|(.+?)\[\d*\]', t)
            assert m, f'{typename}: {t} cannot be indexed'
            t = m.group(1) or m.group(3)
            continue
        cls = _ros_class(t)
        types = cls.get_fields_and_field_types()
        assert f in types, f'{typename}: {t} has no field {f!r} ({sorted(types)})'
        t = types[f]
        if '/' in t and '<' not in t and '[' not in t:
            t = t.replace('/', '/msg/', 1) if '/msg/' not in t else t
    return t


def _split_path(path: str, topics) -> tuple[str, list[str]]:
    topic = max((t for t in topics if path.startswith(t + '.')), key=len, default=None)
    assert topic, f'{path}: no known topic'
    rest = path[len(topic) + 1:]
    return topic, [p for p in re.split(r'\.|(\[\d+\])', rest) if p]


@pytest.mark.parametrize('name', ['live.json', 'bag.json', 'bag-vector3.json'])
def test_the_shipped_layout_is_the_generated_one(name):
    gen = L.LAYOUTS[name]()
    shipped = json.loads((ROOT / 'config' / 'foxglove' / name).read_text())
    assert shipped == gen, 'regenerate: python -m ibnlf_ros.live.layouts config/foxglove'


def _placed(node) -> list[str]:
    if isinstance(node, str):
        return [node]
    assert set(node) == {'first', 'second', 'direction', 'splitPercentage'}, node
    assert node['direction'] in ('row', 'column') and 0 < node['splitPercentage'] < 100
    return _placed(node['first']) + _placed(node['second'])


@pytest.mark.parametrize('layout', [L.live_layout(), L.bag_layout(), L.bag_layout(True)],
                         ids=['live', 'bag', 'bag-vector3'])
def test_every_panel_is_placed_once(layout):
    placed = _placed(layout['layout'])
    assert sorted(placed) == sorted(layout['configById'])
    assert len(placed) == len(set(placed))


def _state_label(path: str) -> str | None:
    """The label of the ~/controller_state value a path plots (None: another topic)."""
    m = re.fullmatch(re.escape(STATE) + r'\.position\[(\d+)\]', path)
    return STATE_LABELS[int(m.group(1))] if m else None


# what each plotted series shows: its label in the layout -> the state label it must read
_MEANING = {'x_': 'task_position', 'x_d': 'task_reference', 'z_': 'tracking_error',
            '|W_': 'weight_norms', 'tau_': 'task_force', 'margin_': 'barrier_margin',
            'p_hat_': 'robust_gains'}


def _meant(label: str) -> str:
    key = max((k for k in _MEANING if label.startswith(k)), key=len)
    n = int(label.rstrip('|')[-1])
    return f'{_MEANING[key]}.{"xyz"[n - 1]}'


def test_the_live_layout_plots_fields_of_advertised_channels():
    paths = L.plot_paths(L.live_layout())
    assert len(paths) >= 20
    # the state comes from ~/controller_state, each series from the value its label names
    layout = L.live_layout()
    for cfg in layout['configById'].values():
        for series in cfg.get('paths', []):
            label = _state_label(series['value'])
            if label is not None:
                assert label == _meant(series['label']), (series['value'], series['label'])
    assert sum(_state_label(p) is not None for _, p, _ in paths) == 21
    topics = set(ROS_TYPES) | set(JSON_SCHEMAS)
    for _, path, stamp in paths:
        assert stamp == 'receiveTime'          # the server's log times are the stamps
        topic, fields = _split_path(path, topics)
        if topic in JSON_SCHEMAS:
            node = JSON_SCHEMAS[topic]
            for f in fields:
                node = node['properties'][f]
            assert node['type'] == 'number', path
        else:
            assert _resolve_ros(ROS_TYPES[topic], fields) in ('double', 'float64'), path
    cfg = L.live_layout()['configById']
    assert cfg['3D!scene']['topics'] == {'/live/scene': {'visible': True}}
    assert cfg['RawMessages!changes']['topicPath'] == '/live/parameter_changes'


@pytest.mark.parametrize('vector3', [False, True], ids=['message', 'vector3'])
def test_the_bag_layout_is_fig1_from_the_bags_own_topics(vector3):
    layout = L.bag_layout(vector3)
    paths = L.plot_paths(layout)
    x_topic = f'{CTRL}/task_position' if vector3 else STATE
    for cfg in layout['configById'].values():
        for series in cfg.get('paths', []):
            label = _state_label(series['value'])
            assert (label is None) == (vector3 or not series['value'].startswith(STATE))
            if label is not None:
                assert label == _meant(series['label'])
    panels = {pid for pid, _, _ in paths}
    assert panels == {f'Plot!fig1{k}{i}' for k in 'abcd' for i in (1, 2, 3)}
    for _, path, stamp in paths:
        assert stamp == 'headerStamp'          # sim time, as Fig. 1
        if path.startswith(L.SCRIPT_TOPIC + '.'):
            field = path[len(L.SCRIPT_TOPIC) + 1:].split('.')
            assert field[0] in ('upper', 'lower') and field[1] in 'xyz'
            continue
        topic, fields = _split_path(path, BAG_TYPES)
        assert _resolve_ros(BAG_TYPES[topic], fields) in ('double', 'float64'), path
    # the user script reads two recorded topics and writes what the plots read
    (script,) = layout['userNodes'].values()
    src = script['sourceCode']
    assert f'export const output = "{L.SCRIPT_TOPIC}"' in src
    ins = re.search(r'export const inputs = \[(.*)\];', src).group(1)
    assert {s.strip(' "') for s in ins.split(',')} == {f'{CTRL}/parameters_in_effect',
                                                        x_topic}
    assert f'Input<"{x_topic}">["message"]["header"]' in src     # JointState has a header
    assert L.SCRIPT_TOPIC.startswith('/studio_script/')    # where Foxglove wants outputs
    # the script reads fields that ParameterEvent really has
    assert _resolve_ros('rcl_interfaces/msg/ParameterEvent', ['changed_parameters']) \
        .startswith('sequence<rcl_interfaces/Parameter')
    assert _resolve_ros('rcl_interfaces/msg/Parameter', ['value', 'double_array_value']) == \
        'sequence<double>'
