"""Scenario files: the one loader, the paper's numbers, bad files refused with the reason."""

import numpy as np
import pytest

from ibnlf_ros.core.errors import ScenarioError
from ibnlf_ros.scenario import load_scenario
from sim_plant.config import PlantConfig


def test_paper_scenario_holds_the_papers_numbers(paper):
    p = paper.controller_params
    assert paper.duration == 10.0
    assert p.kc.tolist() == [0.25, 1.3, 1.3]
    assert p.kz.tolist() == [5.0] * 3 and p.kw.tolist() == [100.0, 10.0, 10.0]
    assert p.gamma.tolist() == [100.0] * 3 and p.sigma.tolist() == [1.0] * 3
    assert p.nn.nodes == 512 and p.nn.centers == 'literal' and p.nn.width == 25.0
    assert p.delta.tolist() == [0.1] * 3 and p.sigma_p.tolist() == [0.1] * 3
    cfg = PlantConfig(paper.plant)
    q0, dq0 = cfg.initial_state()
    from ibnlf_ros.core.kinematics import RRPKinematics
    assert np.allclose(RRPKinematics().fk(q0), [0.21, 0.64, 0.84])
    assert np.all(dq0 == 0) and cfg.dt == 0.001 and cfg.substeps == 4
    x, _, _ = paper.make_reference().sample(np.array([0.0, 0.5]))
    assert np.allclose(x, [[0.2, -1.0, 0.0], [0.2, 0.0, 1.0]], atol=1e-15)


def test_every_paper_number_has_a_source_comment():
    from ibnlf_ros.scenario import scenario_dir
    for line in (scenario_dir() / 'paper.yaml').read_text().splitlines():
        s = line.strip()
        if ':' in s and any(ch.isdigit() for ch in s.split(':', 1)[1].split('#')[0]):
            assert '#' in s, f'no source comment: {s}'


@pytest.mark.parametrize('text,msg', [
    ('[1, 2', 'not valid YAML'),
    ('- a\n- b\n', 'expected a mapping of node sections'),
    ('/**: {ros__parameters: {duration: -1.0}}\n', 'duration must be a number > 0'),
    ('/**: {ros__parameters: {duration: 1.0}}\nibnlf_controller: {ros__parameters: '
     '{kz: [1.0, 2.0]}}\n', 'kz: expected length 3, got length 2'),
    ('/**: {ros__parameters: {duration: 1.0}}\nreference: {ros__parameters: '
     '{offset: [0.3, 0.0, 0.0]}}\n', 'reference leaves the constraint set on axis'),
])
def test_bad_scenario_files_are_refused_with_the_reason(tmp_path, text, msg):
    f = tmp_path / 'bad.yaml'
    f.write_text(text)
    with pytest.raises(ScenarioError, match=msg):
        load_scenario(str(f))


def test_scenario_with_integer_lists_loads_as_floats(tmp_path):
    f = tmp_path / 'ints.yaml'
    f.write_text('/**: {ros__parameters: {duration: 1}}\n'
                 'ibnlf_controller: {ros__parameters: {kz: [4, 4, 4], kw: [100, 10, 10], '
                 'state_timeout: 1, nn: {width: 25}}}\n'
                 'plant: {ros__parameters: {dt: 0.001, initial_position: [0.21, 0.64, 0.84], '
                 'effort_limit: [1000, 1000, 1000]}}\n')
    sc = load_scenario(str(f))
    assert sc.controller['kz'] == [4.0, 4.0, 4.0] and type(sc.controller['kz'][0]) is float
    assert type(sc.controller['state_timeout']) is float and sc.duration == 1.0
    assert sc.controller_params.kw.tolist() == [100.0, 10.0, 10.0]
    assert PlantConfig(sc.plant).effort_limit.tolist() == [1000.0] * 3


@pytest.mark.parametrize('section,text,msg', [
    ('ibnlf_controller', '{joints: [a, a, b]}', r"joints: expected distinct values"),
    ('ibnlf_controller', '{kc: [0.25, 1.3, 1.0e+200]}', r'kc: expected every value <= 100'),
])
def test_scenario_refuses_repeated_joints_and_overflowing_values(tmp_path, section, text, msg):
    f = tmp_path / 'bad.yaml'
    f.write_text(f'/**: {{ros__parameters: {{duration: 1.0}}}}\n'
                 f'{section}: {{ros__parameters: {text}}}\n')
    with pytest.raises(ScenarioError, match=msg):
        load_scenario(str(f))


def test_reference_leaving_the_box_between_its_points_is_refused(tmp_path):
    # waypoints rest to rest stay between their points: at kc they are refused exactly
    f = tmp_path / 'edge.yaml'
    f.write_text('/**: {ros__parameters: {duration: 1.0}}\n'
                 'reference: {ros__parameters: {type: waypoints, waypoint_times: [0.0, 1.0], '
                 'waypoints: [0.2, 0.6, 0.8, 0.25, 0.6, 0.8]}}\n')
    with pytest.raises(ScenarioError, match=r'reference leaves the constraint set on axis '
                                            r'\[1\]: max \|x_d\| = \[0.25'):
        load_scenario(str(f))


def test_missing_scenario_file():
    with pytest.raises(ScenarioError, match="scenario file '/no/such.yaml' does not exist"):
        load_scenario('/no/such.yaml')


def test_reference_segments_cover_a_long_trajectory_without_gaps():
    from ibnlf_ros.core.reference import PointTrajectory
    from ibnlf_ros.nodes.reference_node import segment_points
    sc = load_scenario('paper')
    ref = sc.make_reference()
    t0, t1 = 34.0, 36.0
    rel, x, dx, ddx = segment_points(ref, t0, t1, 0.01)
    assert rel[0] == 0.0 and rel[-1] == pytest.approx(2.0) and len(rel) == 201
    seg = PointTrajectory(rel, x, dx, ddx)
    ts = np.linspace(0.0, 2.0, 777)
    for got, want in zip(seg.sample(ts), ref.sample(t0 + ts)):
        assert np.max(np.abs(got - want)) < 1e-8
