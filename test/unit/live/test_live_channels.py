"""The live view's plain data (ibnlf_ros/live/channels.py) and its conversions of parameter
values (ibnlf_ros/live/node.py), against independent references: rclpy's CDR serialiser for
the stamps, the Foxglove SDK's JSON schema of foxglove.SceneUpdate for the scene, and the
rules ``ros2 param set`` types values by."""

import json
import math
import struct
import subprocess
import sys

import pytest
from geometry_msgs.msg import Vector3Stamped
from hypothesis import given
from hypothesis import strategies as st
from rcl_interfaces.msg import ParameterType
from rclpy.serialization import serialize_message
from repo import ROOT

from ibnlf_ros.live import channels as C
from ibnlf_ros.live.node import is_loopback, parse_args, python_of, ros_value


@given(sec=st.integers(0, 2 ** 31 - 1), nsec=st.integers(0, 999_999_999))
def test_stamp_read_from_the_cdr_bytes_equals_the_serialised_stamp(sec, nsec):
    m = Vector3Stamped()
    m.header.stamp.sec, m.header.stamp.nanosec = sec, nsec
    m.header.frame_id = 'world'
    m.vector.x = 1.5
    raw = serialize_message(m)
    assert C.stamp_ns_of_cdr(raw) == sec * 1_000_000_000 + nsec
    big = b'\x00\x00\x00\x00' + struct.pack('>iI', sec, nsec)   # big-endian CDR
    assert C.stamp_ns_of_cdr(big) == sec * 1_000_000_000 + nsec


def test_a_short_message_is_refused_with_its_length():
    with pytest.raises(ValueError, match='at least 12 bytes, got 5'):
        C.stamp_ns_of_cdr(b'\x00\x01\x00\x00\x01')


def test_parameter_sets_judge_each_sample_by_the_set_in_force():
    s = C.ParameterSets()
    assert s.at(5) is None
    assert s.add(1_000, {'kc': [0.25, 1.3, 1.3], 'kz': [5.0] * 3}) == {
        'kc': [0.25, 1.3, 1.3], 'kz': [5.0] * 3}
    assert s.add(3_000, {'kc': [0.25, 1.3, 1.3], 'kz': [6.0] * 3}) == {'kz': [6.0] * 3}
    assert s.add(2_000, {'kc': [0.3, 1.3, 1.3], 'kz': [5.0] * 3}) == {'kc': [0.3, 1.3, 1.3]}
    assert s.at(0)['kc'] == [0.25, 1.3, 1.3]         # before the first: the first
    assert s.at(1_999)['kc'] == [0.25, 1.3, 1.3]
    assert s.at(2_000)['kc'] == [0.3, 1.3, 1.3]      # from its own stamp on
    assert s.at(10 ** 12)['kz'] == [6.0] * 3
    assert s.latest()['kz'] == [6.0] * 3 and len(s) == 3


def test_bounds_are_the_box_about_its_centre():
    b = C.bounds_message(2_500_000_001, [0.25, 1.3, 1.0], [0.1, 0.0, -0.5])
    assert b['timestamp'] == {'sec': 2, 'nsec': 500_000_001}
    assert b['lower'] == pytest.approx({'x': -0.15, 'y': -1.3, 'z': -1.5})
    assert b['upper'] == pytest.approx({'x': 0.35, 'y': 1.3, 'z': 0.5})


def test_the_trail_keeps_its_last_points_and_restarts_when_time_goes_back():
    ms = 1_000_000
    t = C.Trail(3)
    for k in range(5):
        t.add(10_000 * ms + k * ms, (k, 0, 0))
    t.add(10_004 * ms, (9, 9, 9))         # the same sample again: kept once
    assert [p[0] for _, p in t.points] == [2.0, 3.0, 4.0]
    t.add(10_001 * ms, (8, 0, 0))         # an older sample of this run (another topic's,
    assert [p[0] for _, p in t.points] == [2.0, 3.0, 4.0]      # late): skipped
    t.add(10_004 * ms - C.Trail.RESTART_NS - 1, (7, 0, 0))    # more than 0.1 s back: a new run
    assert list(t.points) == [(10_004 * ms - C.Trail.RESTART_NS - 1, (7.0, 0.0, 0.0))]
    with pytest.raises(ValueError, match='at least 2 points, got 1'):
        C.Trail(1)


def _conforms(value, schema, where='$'):
    """The parts of JSON Schema that foxglove.SceneUpdate uses: type, properties, required,
    items, oneOf of consts, minimum/maximum. Returns the first mismatch or None."""
    if 'oneOf' in schema:
        if not any(_conforms(value, s, where) is None for s in schema['oneOf']):
            return f'{where}: {value!r} matches none of oneOf'
        return None
    if 'const' in schema:
        return None if value == schema['const'] else f'{where}: {value!r} != const'
    t = schema.get('type')
    kinds = {'object': dict, 'array': list, 'string': str, 'boolean': bool,
             'integer': int, 'number': (int, float)}
    if t and not isinstance(value, kinds[t]) or (t in ('integer', 'number') and
                                                 isinstance(value, bool)):
        return f'{where}: {value!r} is not {t}'
    if t in ('integer', 'number'):
        if 'minimum' in schema and value < schema['minimum']:
            return f'{where}: {value} < minimum'
        if 'maximum' in schema and value > schema['maximum']:
            return f'{where}: {value} > maximum'
    if t == 'object':
        for r in schema.get('required', []):
            if r not in value:
                return f'{where}: missing {r}'
        for k, v in value.items():
            if 'properties' not in schema:       # a free-form object
                break
            if k not in schema['properties']:
                return f'{where}: unknown field {k}'
            err = _conforms(v, schema['properties'][k], f'{where}.{k}')
            if err:
                return err
    if t == 'array':
        for i, v in enumerate(value):
            err = _conforms(v, schema['items'], f'{where}[{i}]')
            if err:
                return err
    return None


def test_the_scene_is_a_valid_foxglove_scene_update():
    schema = json.loads(C.scene_schema())
    assert schema['title'] == 'foxglove.SceneUpdate'
    trail = C.Trail(10)
    for k in range(4):
        trail.add(k * 1_000_000, (0.1 * k, 0.2, 0.3))
    path = C.points_json([(0, 0, 0), (0.1, 0.2, 0.3)])
    msg = json.loads(C.scene_update(3_000_000, 'world', [0.25, 1.3, 1.3], [0.0, 0.0, 0.0],
                                    path, trail))
    assert _conforms(msg, schema) is None, _conforms(msg, schema)
    ents = {e['id']: e for e in msg['entities']}
    assert ents['constraint_box']['cubes'][0]['size'] == pytest.approx(
        {'x': 0.5, 'y': 2.6, 'z': 2.6})
    assert len(ents['reference_path']['lines'][0]['points']) == 2
    trail_pts = ents['end_effector']['lines'][0]['points']
    assert [p['x'] for p in trail_pts] == pytest.approx([0.0, 0.1, 0.2, 0.3])
    assert ents['end_effector']['spheres'][0]['pose']['position']['x'] == pytest.approx(0.3)
    # the derived channels' own schemas are valid JSON and their messages conform
    b = C.bounds_message(1, [1, 1, 1], [0, 0, 0])
    assert _conforms(json.loads(C.dumps(b)), C.BOUNDS_SCHEMA) is None
    ch = C.change_message(1, '/ibnlf_controller', {'kz': [6.0] * 3}, {'kz': [6.0] * 3})
    assert _conforms(json.loads(C.dumps(ch)), C.CHANGE_SCHEMA) is None


def test_the_scene_without_a_set_or_path_has_only_what_is_known():
    msg = json.loads(C.scene_update(0, 'world', None, [0, 0, 0], None, C.Trail(2)))
    assert msg == {'deletions': [], 'entities': []}


def test_the_trail_keeps_finite_points_only_and_its_text_is_json():
    t = C.Trail(4)
    t.add(1, (0.1, float('nan'), 0.0))
    t.add(2, (1e-300, -2.5, 3.0))
    assert [p for _, p in t.points] == [(1e-300, -2.5, 3.0)]
    assert json.loads(t.texts[0]) == {'x': 1e-300, 'y': -2.5, 'z': 3.0}


@pytest.mark.parametrize('value, kind, field, expected', [
    (True, ParameterType.PARAMETER_BOOL, 'bool_value', True),
    (4, ParameterType.PARAMETER_INTEGER, 'integer_value', 4),
    (4.5, ParameterType.PARAMETER_DOUBLE, 'double_value', 4.5),
    ('iblf', ParameterType.PARAMETER_STRING, 'string_value', 'iblf'),
    ([1, 2, 3], ParameterType.PARAMETER_INTEGER_ARRAY, 'integer_array_value', [1, 2, 3]),
    ([1, 2.5, 3], ParameterType.PARAMETER_DOUBLE_ARRAY, 'double_array_value', [1.0, 2.5, 3.0]),
    ([True, False], ParameterType.PARAMETER_BOOL_ARRAY, 'bool_array_value', [True, False]),
    (['a', 'b'], ParameterType.PARAMETER_STRING_ARRAY, 'string_array_value', ['a', 'b']),
])
def test_values_from_the_app_are_typed_as_ros2_param_set_types_them(value, kind, field,
                                                                    expected):
    v = ros_value(value)
    assert v.type == kind
    assert list(getattr(v, field)) == expected if isinstance(expected, list) else \
        getattr(v, field) == expected
    assert python_of(v) == expected


def test_an_empty_list_takes_the_declared_type_and_mixed_values_are_refused():
    assert ros_value([], 'double_array').type == ParameterType.PARAMETER_DOUBLE_ARRAY
    assert ros_value([], 'string_array').type == ParameterType.PARAMETER_STRING_ARRAY
    with pytest.raises(ValueError, match=r"one type, got \[1, 'a'\]"):
        ros_value([1, 'a'])
    with pytest.raises(ValueError, match=r"cannot hold \{'a': 1\} \(dict\)"):
        ros_value({'a': 1})
    assert math.isnan(python_of(ros_value(float('nan'))))


def test_command_line_defaults_and_refusals(capsys):
    a = parse_args([])
    assert (a.host, a.port, a.controller, a.rate) == ('127.0.0.1', 8765, '/ibnlf_controller',
                                                     50.0)
    assert parse_args(['--controller', '/ns/ctl/']).controller == '/ns/ctl'
    for argv, said in ((['--port', '70000'], '--port must be in [0, 65535], got 70000'),
                       (['--rate', '0'], '--rate must be a number of Hz in [1, 1000], got 0.0'),
                       (['--rate', 'nan'], 'got nan'),
                       (['--trail', '1'], 'at least 2 points, got 1'),
                       (['--controller', 'ctl'], "fully qualified node name like "
                                                 "/ibnlf_controller, got 'ctl'")):
        with pytest.raises(SystemExit) as e:
            parse_args(argv)
        assert e.value.code == 2
        assert said in capsys.readouterr().err


def test_loopback_addresses():
    assert all(is_loopback(h) for h in ('127.0.0.1', '127.3.2.1', '::1', 'localhost'))
    assert not any(is_loopback(h) for h in ('0.0.0.0', '::', '192.168.1.10', 'example.org'))


def test_only_the_live_node_loads_the_foxglove_sdk():
    code = ('import sys\n'
            'import ibnlf_ros.core.controller, ibnlf_ros.nodes.controller_node\n'
            'import sim_plant.plant_node, ibnlf_ros.bag.record, ibnlf_ros.demo\n'
            'import ibnlf_ros.analysis.analyze, ibnlf_ros.live.node\n'
            'assert "foxglove" not in sys.modules, "foxglove imported"\n'
            'print("ok")\n')
    r = subprocess.run([sys.executable, '-c', code], cwd=ROOT, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == 'ok', r.stderr


def test_demo_refuses_bad_live_options_before_starting_anything(capsys, tmp_path):
    from ibnlf_ros.demo import main
    for argv, said in ((['--live', '--live-port', '70000'],
                        '--live-port must be in [0, 65535], got 70000'),
                       (['--live', '--live-wait', '-1'], '--live-wait must be >= 0, got -1')):
        with pytest.raises(SystemExit) as e:
            main(argv + ['--out', str(tmp_path / 'out')])
        assert e.value.code == 2
        assert said in capsys.readouterr().err
    assert not (tmp_path / 'out').exists()
