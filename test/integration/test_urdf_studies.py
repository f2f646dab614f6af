"""The safety and study commands on a URDF scenario (issue 13, docs/history.md): the 7-joint Panda.

Initial states inside the box and the joint limits, the sampled gravity bound against
independent configurations, the batched URDF plant (a payload per run) against single runs,
tiny `safety panda` and `study panda` runs through main(), and the clear refusals.
"""

import csv
import json

import numpy as np
import pytest

from ibnlf_ros.core.errors import ScenarioError
from ibnlf_ros.offline.montecarlo import SIGMA_MIN, sample_initial_states
from ibnlf_ros.offline.safety import (
    FEASIBLE_FRACTION,
    disturbance_bound,
    draw_feasible,
    gravity_bound,
    sweep_joint,
    with_limits,
)
from ibnlf_ros.offline.safety import main as safety_main
from ibnlf_ros.offline.study import StudySpec, study_scenario
from ibnlf_ros.offline.study import main as study_main
from ibnlf_ros.scenario import load_scenario
from sim_plant.config import PlantConfig
from sim_plant.urdf_dynamics import UrdfDynamics

NOISE = (1e-4, 1e-3)


@pytest.fixture(scope='module')
def panda():
    return with_limits(load_scenario('panda'), None, NOISE, 1.0, 0)


def _in_box_configurations(sc, count, seed):
    """Independent of the code under test: uniform in the joint limits, tip in the box."""
    kin = sc.kinematics
    p = sc.controller_params
    lo, hi = kin.position_limits
    rng = np.random.default_rng(seed)
    found = []
    while sum(len(f) for f in found) < count:
        q = rng.uniform(lo, hi, (4000, kin.n))
        found.append(q[np.all(np.abs(kin.fk(q) - p.box_center) < p.kc, axis=1)])
    return np.concatenate(found)[:count]


def test_urdf_draws_are_inside_the_box_the_limits_and_well_conditioned(panda):
    kin, p = panda.kinematics, panda.controller_params
    q0, payload, x0 = sample_initial_states(panda, 40, seed=3, fill=0.9, max_payload=1.0)
    assert q0.shape == (40, 7) and x0.shape == (40, 3) and payload.shape == (40,)
    assert np.all(np.abs(x0 - p.box_center) < 0.9 * p.kc)
    np.testing.assert_allclose(kin.fk(q0), x0, atol=1e-12)
    lo, hi = kin.position_limits
    assert np.all(q0 > lo) and np.all(q0 < hi)
    assert np.min(np.linalg.svd(kin.jacobian(q0), compute_uv=False)[:, -1]) >= SIGMA_MIN
    assert np.all((payload >= 0.0) & (payload <= 1.0))
    # spread over the box, not piled at the start: every axis covers most of +-0.9 kc
    span = (x0.max(0) - x0.min(0)) / (2 * 0.9 * p.kc)
    assert np.all(span > 0.6), span
    again = sample_initial_states(panda, 40, seed=3, fill=0.9, max_payload=1.0)
    assert np.array_equal(again[0], q0)


def test_gravity_bound_covers_independent_in_box_configurations(panda):
    q = _in_box_configurations(panda, 600, seed=123)
    cfg = PlantConfig(panda.plant)
    worst = np.zeros((3, 7))
    for k, m in enumerate((0.0, 0.5, 1.0)):
        G = np.abs(cfg.make_dynamics(m).gravity(q))      # a model built with the payload
        bound = gravity_bound(panda, np.array([m]))[0]
        assert np.all(G <= bound), (m, G.max(0), bound)
        worst[k] = G.max(0)
    # not vacuous: the bound is within the safety factor (and sampling) of what is met
    b = gravity_bound(panda, np.array([0.0, 0.5, 1.0]))
    assert np.all(b[:, 1:4] < 1.3 * worst[:, 1:4])
    assert np.all(b[:, 1:4] > 10.0)                      # shoulder/elbow carry the arm
    assert np.all(np.diff(b[:, 1:4], axis=0) > 0.0)      # a payload adds gravity


def test_disturbance_bound_and_limits_are_sized_by_the_joint_count(panda):
    lim = panda.controller_params.effort_limit
    np.testing.assert_array_equal(lim, [87, 87, 87, 87, 12, 12, 12])       # the URDF's
    cfg = PlantConfig(panda.plant)
    assert cfg.effort_limit.shape == (7,) and cfg.disturbance.shape == (7,)
    sc50 = with_limits(load_scenario('panda'), 50.0, NOISE, 1.0, 0)
    np.testing.assert_array_equal(sc50.controller_params.effort_limit, [50.0] * 7)
    np.testing.assert_array_equal(PlantConfig(sc50.plant).effort_limit, [50.0] * 7)
    payload = np.array([0.0, 1.0])
    np.testing.assert_allclose(disturbance_bound(panda, payload),
                               np.maximum(FEASIBLE_FRACTION * lim
                                          - gravity_bound(panda, payload), 0.0))
    dr = draw_feasible(panda, 12, seed=0)
    assert dr['d'].shape == (12, 7)
    assert np.all(np.abs(dr['d']) <= dr['bound'])
    ratio = np.max((np.abs(dr['d']) + gravity_bound(panda, dr['payload'])) / lim, axis=1)
    assert np.all(ratio <= FEASIBLE_FRACTION + 1e-12)
    assert sweep_joint(panda) == 1                       # joint 2 carries the most gravity


def test_batched_urdf_plant_equals_one_model_per_payload(panda):
    cfg = PlantConfig(panda.plant)
    payloads = np.array([0.0, 0.7, 0.7, 1.0])
    rng = np.random.default_rng(5)
    q = sample_initial_states(panda, 4, seed=1)[0]
    dq = rng.normal(0.0, 0.5, (4, 7))
    tau = rng.normal(0.0, 5.0, (4, 7))
    batch = cfg.make_dynamics(0.0, payloads)
    acc = batch.acceleration(q, dq, tau)
    for i, m in enumerate(payloads):
        one = cfg.make_dynamics(m)
        np.testing.assert_allclose(acc[i], one.acceleration(q[i], dq[i], tau[i]), atol=1e-12)
        np.testing.assert_allclose(batch.gravity(q)[i], one.gravity(q[i]), atol=1e-12)
    assert not np.allclose(acc[0], cfg.make_dynamics(1.0).acceleration(q[0], dq[0], tau[0]))
    with pytest.raises(ValueError, match=r'4 runs.*\(4, 7\).*\(2, 7\)'):
        batch.acceleration(q[:2], dq[:2], tau[:2])
    with pytest.raises(ValueError, match='payload must be finite and >= 0'):
        UrdfDynamics(cfg.urdf, cfg.joints, 'panda_hand_tcp', payload=[0.1, -1.0])


def test_safety_panda_through_main_writes_its_outputs_with_no_violation(tmp_path, capsys):
    out = tmp_path / 'safety'
    rc = safety_main(['panda', '--runs', '4', '--duration', '1', '--out', str(out),
                      '--sweep-runs', '1', '--sweep-duration', '1.2'])
    assert rc == 0
    s = json.loads((out / 'summary.json').read_text())
    f = s['feasible']
    assert f['runs'] == 4 and f['runs_with_violations'] == 0 and f['total_violations'] == 0
    assert f['worst_abs_x_over_kc'] < 1.0
    assert f['max_load_ratio'] <= FEASIBLE_FRACTION + 1e-9
    assert len(f['peak_tau']) == 7
    assert s['effort_limit'] == [87.0] * 4 + [12.0] * 3
    assert s['sweep_joint'] == 2 and len(s['sweep']) == 13
    rows = list(csv.DictReader(open(out / 'runs.csv')))
    feas = [r for r in rows if r['set'] == 'feasible']
    sweep = [r for r in rows if r['set'] == 'sweep']
    assert len(feas) == 4 and len(sweep) == 13
    assert 'd_7' in rows[0] and 'peak_tau_7' in rows[0]
    for r in sweep:            # the sweep loads joint 2 only
        assert all(float(r[f'd_{j}']) == 0.0 for j in (1, 3, 4, 5, 6, 7))
    assert (out / 'figure.png').read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    assert 'safety: feasible set: 0 of 4 runs left the box' in capsys.readouterr().err


def test_study_panda_runs_iblf_and_nn_on_the_same_draws(tmp_path):
    out = tmp_path / 'study'
    rc = study_main(['panda', '--laws', 'iblf,nn', '--runs', '2', '--duration', '1',
                     '--out', str(out)])
    assert rc == 0
    s = json.loads((out / 'summary.json').read_text())
    assert set(s['laws']) == {'iblf', 'nn'}
    assert s['laws']['iblf']['violation_rate'] == 0.0
    assert s['effort_limit'] == [87.0] * 4 + [12.0] * 3
    rows = list(csv.DictReader(open(out / 'runs.csv')))
    assert len(rows) == 4 and {r['law'] for r in rows} == {'iblf', 'nn'}
    for i in range(2):         # the same draw for both laws
        a, b = (next(r for r in rows if r['law'] == law and r['run'] == str(i))
                for law in ('iblf', 'nn'))
        assert [a[f'd_{j}'] for j in range(1, 8)] == [b[f'd_{j}'] for j in range(1, 8)]
        assert a['x0_1'] == b['x0_1']
    assert '| iblf |' in (out / 'table.md').read_text()
    assert (out / 'figure.png').read_bytes()[:4] == b'\x89PNG'


def test_study_panda_refuses_the_compiled_engine_naming_law_engine_and_model(tmp_path,
                                                                            capsys):
    rc = study_main(['panda', '--laws', 'iblf', '--runs', '1', '--duration', '1',
                     '--compiled', '--out', str(tmp_path / 'c')])
    assert rc == 2
    err = capsys.readouterr().err
    assert '--compiled' in err and 'RRP arm only' in err and "'urdf'" in err
    assert 'panda' in err
    with pytest.raises(ScenarioError, match='RRP arm only'):
        study_scenario(StudySpec('panda', 1, compiled=True))


def test_graze_and_waypoints_references_are_about_box_center():
    for kind in ('graze', 'waypoints'):
        sc = study_scenario(StudySpec('panda', 1, duration=4.0, limit=None, reference=kind))
        p = sc.controller_params
        t = np.linspace(0.0, sc.duration, 801)
        xd = np.array([sc.make_reference().sample(ti)[0] for ti in t])
        rel = np.abs(xd - p.box_center) / p.kc
        assert np.all(rel < 1.0)
        if kind == 'graze':    # passes within 3 % of both moving faces
            assert np.all(rel.max(0)[1:] > 0.95)
        else:                  # the corners at +-0.7 kc in (x2, x3), x1 at the centre
            np.testing.assert_allclose(rel.max(0)[1:], 0.7, atol=1e-9)
            np.testing.assert_allclose(xd[:, 0], p.box_center[0], atol=1e-12)


def test_a_diverging_run_is_held_and_flagged_while_the_others_go_on():
    from sim_plant.arm import SimulatedArm
    from sim_plant.dynamics import PlantDivergedError
    cfg = PlantConfig({'effort_limit': [1e5] * 3, 'dt': 0.001, 'substeps': 1})
    q0 = np.array([[0.2, 1.0, 0.5], [0.2, 1.0, 0.5]])
    tau = np.array([[0.0, 0.0, 9.8], [0.0, 0.0, 1e5]])   # run 1: 1e5 N on a 1 kg joint
    arm = SimulatedArm(cfg, q0, np.zeros_like(q0), freeze_diverged=True)
    alone = SimulatedArm(cfg, q0[:1], np.zeros((1, 3)))
    held = None
    for _ in range(300):
        arm.advance(tau)
        alone.advance(tau[:1])
        if arm.diverged[1] and held is None:
            held = arm.q[1].copy(), arm.t
    assert arm.diverged.tolist() == [False, True]
    assert held is not None and arm.diverged_at[1] == pytest.approx(held[1])
    assert np.all(np.isfinite(arm.q)) and np.array_equal(arm.q[1], held[0])
    np.testing.assert_array_equal(arm.q[0], alone.q[0])   # run 0 as if alone
    plain = SimulatedArm(cfg, q0, np.zeros_like(q0))
    with pytest.raises(PlantDivergedError, match='run 1'):
        for _ in range(300):
            plain.advance(tau)
