"""params.yamlfile: scientific notation is a number, as rcl reads a parameters file (held
to rcl itself by test/ros/test_params_ros.py); a scenario written that way loads."""

import pytest

from ibnlf_ros.core.errors import ParameterError
from ibnlf_ros.params import yamlfile
from ibnlf_ros.params.ros import check_params_files
from ibnlf_ros.scenario import load_scenario


@pytest.mark.parametrize('text, value', [
    ('1e-4', 1e-4), ('5E3', 5000.0), ('1.5e5', 150000.0), ('-2e+3', -2000.0),
    ('.5e3', 500.0), ('1.0e-5', 1e-5), ('0.25', 0.25), ('3', 3), ('"1e-4"', '1e-4'),
    ("'5E3'", '5E3'), ('1e', '1e'), ('e5', 'e5'), ('1e-4x', '1e-4x'), ('abc', 'abc'),
])
def test_a_scalar_reads_as_rcl_reads_it(text, value):
    got = yamlfile.load(f'v: {text}')['v']
    assert got == value and type(got) is type(value)


def test_a_scenario_with_scientific_notation_loads(tmp_path):
    f = tmp_path / 'sci.yaml'
    f.write_text('/**: {ros__parameters: {duration: 1e0}}\n'
                 'ibnlf_controller: {ros__parameters: {sigma: [1e-4, 1e-4, 1e-4], '
                 'gamma: [2e4, 2e4, 2e4]}}\n'
                 'plant: {ros__parameters: {dt: 1e-3, initial_position: [0.21, 0.64, 0.84]}}\n')
    sc = load_scenario(str(f))
    assert sc.controller_params.sigma.tolist() == [1e-4] * 3
    assert sc.controller_params.gamma.tolist() == [2e4] * 3 and sc.duration == 1.0


def test_a_params_file_mixing_an_integer_with_scientific_notation_is_named(tmp_path):
    """rcl reads [1, 1e-4, 2] as an integer, a double and an integer and refuses the file
    with a line number; the check before rclpy.init names the field."""
    f = tmp_path / 'mixed.yaml'
    f.write_text('ibnlf_controller:\n  ros__parameters:\n    kz: [1, 1e-4, 2]\n')
    with pytest.raises(ParameterError, match=r'^kz: \[1, 0.0001, 2\] in .*mixes integers'):
        check_params_files(['--ros-args', '--params-file', str(f)])
