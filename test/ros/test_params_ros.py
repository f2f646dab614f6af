"""Parameters on a real rclpy node (in-process, on loopback): a parameters file with integer
lists, ``ros2 param set`` with integers (a SetParameters request), and bad start-up files that
end in one ParameterError line naming the field, never an rclpy traceback."""

import os
import re

import pytest
import rclpy
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.msg import ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rosutil import new_domain

from ibnlf_ros.core.errors import ParameterError
from ibnlf_ros.params.controller import CONTROLLER_NODE, CONTROLLER_SCHEMA
from ibnlf_ros.params.plant import PLANT_NODE, PLANT_SCHEMA
from ibnlf_ros.params.ros import (
    check_params_files,
    declare_schema,
    install_validator,
    read_schema,
)


@pytest.fixture
def make_node(tmp_path):
    """make_node(yaml_text=None, name=CONTROLLER_NODE, overrides=()) -> a node in its own
    context, started the way ``ros2 run ... --ros-args --params-file f`` starts one."""
    os.environ['ROS_LOG_DIR'] = str(tmp_path / 'roslog')
    made = []

    def make(text=None, name=CONTROLLER_NODE, overrides=()):
        args = ['--ros-args']
        if text is not None:
            f = tmp_path / f'params{len(made)}.yaml'
            f.write_text(text)
            args += ['--params-file', str(f)]
        ctx = rclpy.Context()
        domain = int(os.environ.get('ROS_DOMAIN_ID', new_domain()))
        rclpy.init(context=ctx, args=args, domain_id=domain)
        node = Node(name, context=ctx, parameter_overrides=list(overrides))
        made.append((ctx, node))
        return node

    yield make
    for ctx, node in made:
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)


def _file(body: str, node: str = CONTROLLER_NODE) -> str:
    return f'{node}:\n  ros__parameters:\n' + ''.join(f'    {line}\n'
                                                       for line in body.splitlines())


def test_params_file_with_integer_lists_is_read_as_doubles(make_node):
    node = make_node(_file('kz: [4, 4, 4]\nkw: [100, 10, 10]\nstate_timeout: 1\n'
                           'nn:\n  width: 25'))
    declare_schema(node, CONTROLLER_SCHEMA)
    v = read_schema(node, CONTROLLER_SCHEMA)
    assert v['kz'] == [4.0, 4.0, 4.0] and all(type(k) is float for k in v['kz'])
    assert v['kw'] == [100.0, 10.0, 10.0] and type(v['state_timeout']) is float
    assert v['nn.width'] == 25.0 and type(v['nn.width']) is float
    assert node.get_parameter('kz').type_ == Parameter.Type.DOUBLE_ARRAY
    assert node.get_parameter('state_timeout').type_ == Parameter.Type.DOUBLE


def test_integer_overrides_are_read_as_doubles(make_node):
    node = make_node(overrides=[Parameter('kz', value=[4, 4, 4]),
                                Parameter('state_timeout', value=2)])
    declare_schema(node, CONTROLLER_SCHEMA)
    v = read_schema(node, CONTROLLER_SCHEMA)
    assert v['kz'] == [4.0, 4.0, 4.0] and v['state_timeout'] == 2.0


def test_plant_params_file_with_integers(make_node):
    node = make_node(_file('effort_limit: [1000, 1000, 1000]\ndt: 1\nsubsteps: 4',
                           PLANT_NODE), PLANT_NODE)
    declare_schema(node, PLANT_SCHEMA)
    v = read_schema(node, PLANT_SCHEMA)
    assert v['effort_limit'] == [1000.0] * 3 and v['dt'] == 1.0 and v['substeps'] == 4


@pytest.mark.parametrize('body,msg', [
    ('robot: 5', r'robot: expected a string, got 5'),
    ('kz: [1.0, 2.0]', r'kz: expected length 3, got length 2: \[1.0, 2.0\]'),
    ('kz: [a, b, c]', r"kz: expected a number, got 'a'"),
    ('state_timeout: -1.0', r'state_timeout: expected every value > 0, got -1.0'),
    ('max_adaptation_dt: 0.0', r'max_adaptation_dt: expected every value > 0, got 0.0'),
    ('kc: [0.25, 1.3, 1000.0]', r'kc: expected every value <= 100, got \[0.25, 1.3, 1000.0\]'),
    ('fault_action: explode', r"fault_action: expected one of \['zero_effort', 'hold_last'"
                              r".*got 'explode'"),
    ('joints: [a, a, b]', r"joints: expected distinct values, got \['a', 'a', 'b'\]"),
    ("joints: [a, '', b]", r"joints: expected non-empty names, got \['a', '', 'b'\]"),
    ('nn:\n  nodes: 512.5', r'nn.nodes: expected an integer, got 512.5'),
    ('nn:\n  nodes: 0', r'nn.nodes: expected every value >= 1, got 0'),
    ('state_decimation: true', r'state_decimation: expected an integer, got True'),
    ('adaptation_freeze: always', r"adaptation_freeze: expected one of \['limits', 'brakes'\], "
                                  r"got 'always'"),
])
def test_bad_start_up_file_is_one_parameter_error_line_naming_the_field(make_node, body, msg):
    node = make_node(_file(body))
    with pytest.raises(ParameterError, match=r'^' + msg) as info:
        declare_schema(node, CONTROLLER_SCHEMA)
    assert '\n' not in str(info.value)


def test_every_bad_start_up_value_is_named_in_the_one_line(make_node):
    node = make_node(_file('robot: 5\nkz: [1.0, 2.0]\nfault_action: explode'))
    with pytest.raises(ParameterError, match=r'robot: expected a string, got 5; kz: expected '
                                             r'length 3.*; fault_action: expected one of'):
        declare_schema(node, CONTROLLER_SCHEMA)


def test_plant_refuses_repeated_joint_names_at_start_up(make_node):
    node = make_node(_file('joints: [j, j, k]', PLANT_NODE), PLANT_NODE)
    with pytest.raises(ParameterError, match=r"^joints: expected distinct values"):
        declare_schema(node, PLANT_SCHEMA)


def test_set_with_integers_is_accepted_and_stored_as_doubles(make_node):
    node = make_node()
    declare_schema(node, CONTROLLER_SCHEMA)
    install_validator(node, CONTROLLER_SCHEMA)
    r = node.set_parameters_atomically([Parameter('kz', Parameter.Type.INTEGER_ARRAY, [4, 4, 4]),
                                        Parameter('state_timeout', Parameter.Type.INTEGER, 1)])
    assert r.successful, r.reason
    assert node.get_parameter('kz').type_ == Parameter.Type.DOUBLE_ARRAY
    v = read_schema(node, CONTROLLER_SCHEMA)
    assert v['kz'] == [4.0, 4.0, 4.0] and v['state_timeout'] == 1.0


@pytest.mark.parametrize('param,msg', [
    (Parameter('kz', Parameter.Type.INTEGER_ARRAY, [4, 4]), r'kz: expected length 3'),
    (Parameter('kz', Parameter.Type.INTEGER_ARRAY, [4, 4, 0]), r'kz: expected every value > 0'),
    (Parameter('kz', Parameter.Type.STRING_ARRAY, ['4', '4', '4']), r'Wrong parameter type'),
    (Parameter('kc', Parameter.Type.INTEGER_ARRAY, [1, 1, 1000]),
     r'kc: expected every value <= 100'),
])
def test_set_with_bad_integers_is_refused_and_the_old_value_kept(make_node, param, msg):
    node = make_node()
    declare_schema(node, CONTROLLER_SCHEMA)
    install_validator(node, CONTROLLER_SCHEMA)
    before = read_schema(node, CONTROLLER_SCHEMA)
    r = node.set_parameters_atomically([param])
    assert not r.successful and re.search(msg, r.reason), r.reason
    assert read_schema(node, CONTROLLER_SCHEMA) == before


def test_adaptation_freeze_is_set_live_and_a_bad_value_is_refused_naming_it(make_node):
    """adaptation_freeze is live, as safety_mass and max_adaptation_dt: 'brakes' is taken
    and builds the law's parameters; a value not in the choices is refused, the old kept."""
    from ibnlf_ros.params.controller import controller_params_from
    node = make_node()
    declare_schema(node, CONTROLLER_SCHEMA)
    install_validator(node, CONTROLLER_SCHEMA)
    assert read_schema(node, CONTROLLER_SCHEMA)['adaptation_freeze'] == 'limits'
    r = node.set_parameters_atomically([Parameter('adaptation_freeze', Parameter.Type.STRING,
                                                  'brakes')])
    assert r.successful, r.reason
    v = read_schema(node, CONTROLLER_SCHEMA)
    assert controller_params_from(v).adaptation_freeze == 'brakes'
    r = node.set_parameters_atomically([Parameter('adaptation_freeze', Parameter.Type.STRING,
                                                  'brake')])
    assert not r.successful and re.search(r"adaptation_freeze: expected one of \['limits', "
                                          r"'brakes'\], got 'brake'", r.reason), r.reason
    assert read_schema(node, CONTROLLER_SCHEMA) == v


def test_set_parameters_service_with_an_integer_array_as_ros2_param_set_sends_it(make_node):
    """What ``ros2 param set /ibnlf_controller kz "[4, 4, 4]"`` sends: INTEGER_ARRAY."""
    node = make_node()
    declare_schema(node, CONTROLLER_SCHEMA)
    install_validator(node, CONTROLLER_SCHEMA)
    client_node = Node('param_client', context=node.context)
    ex = SingleThreadedExecutor(context=node.context)
    ex.add_node(node)
    ex.add_node(client_node)
    try:
        cli = client_node.create_client(SetParameters, f'/{CONTROLLER_NODE}/set_parameters')
        for _ in range(100):
            if cli.service_is_ready():
                break
            ex.spin_once(timeout_sec=0.05)
        req = SetParameters.Request(parameters=[ParameterMsg(
            name='kz', value=ParameterValue(type=ParameterType.PARAMETER_INTEGER_ARRAY,
                                            integer_array_value=[4, 4, 4]))])
        fut = cli.call_async(req)
        for _ in range(200):
            if fut.done():
                break
            ex.spin_once(timeout_sec=0.05)
        assert fut.done() and fut.result().results[0].successful, fut.result()
        assert read_schema(node, CONTROLLER_SCHEMA)['kz'] == [4.0, 4.0, 4.0]
    finally:
        ex.shutdown()
        client_node.destroy_node()


def test_params_file_mixing_integers_and_decimals_is_named_before_rcl_reads_it(tmp_path):
    good, mixed = tmp_path / 'good.yaml', tmp_path / 'mixed.yaml'
    good.write_text(_file('kz: [4, 4, 4]\nkc: [0.25, 1.3, 1.3]'))
    mixed.write_text(_file('kz: [4, 4.5, 4]\nnn:\n  range_low: [-1, -1.5]'))
    check_params_files(['--ros-args', '--params-file', str(good)])
    check_params_files(None)
    with pytest.raises(ParameterError, match=r'^kz: \[4, 4.5, 4\] in .*mixed.yaml \(node '
                                             r'ibnlf_controller\) mixes integers and decimals.*'
                                             r'\[4.0, 4.5, 4.0\]; nn.range_low: '):
        check_params_files(['--ros-args', '--params-file', str(mixed)])
    # it is what rcl refuses, with a line number only
    with pytest.raises(Exception, match='Sequence should be of same type'):
        rclpy.init(context=rclpy.Context(), args=['--ros-args', '--params-file', str(mixed)])


def test_numbers_in_scientific_notation_are_read_as_rcl_reads_them(tmp_path):
    """The offline loader (params.yamlfile, for scenarios, --set and replay's --params) reads
    a params file's numbers as rcl's own parser does, held to rcl here: 1e-4 is a double to
    ``ros2 run --params-file`` (strtod), while PyYAML's safe loader gives the string
    '1e-4'."""
    from ibnlf_ros.params import yamlfile
    body = ('a: 1e-4\nb: 5E3\nc: 1.5e5\nd: -2e+3\ne: [1e-4, 2.5e-4, 1.0e-5]\nf: 3\n'
            'g: "1e-4"\nh: 0.25\ni: [1, 2]\n')
    f = tmp_path / 'sci.yaml'
    f.write_text(_file(body))
    ctx = rclpy.Context()
    rclpy.init(context=ctx, args=['--ros-args', '--params-file', str(f)],
               domain_id=int(os.environ.get('ROS_DOMAIN_ID', new_domain())))
    try:
        node = Node(CONTROLLER_NODE, context=ctx,
                    automatically_declare_parameters_from_overrides=True)
        rcl = {p.name: p.value for p in node.get_parameters(list('abcdefghi'))}
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)
    mine = yamlfile.load(f.read_text())[CONTROLLER_NODE]['ros__parameters']
    for name, value in rcl.items():
        want = list(value) if not isinstance(value, (str, int, float)) else value
        got = mine[name]
        assert got == want, name
        kinds = [type(v) for v in got] if isinstance(got, list) else type(got)
        assert kinds == ([type(v) for v in want] if isinstance(want, list) else type(want)), name
    assert isinstance(mine['a'], float) and mine['g'] == '1e-4'
