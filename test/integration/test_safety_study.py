"""The feasibility condition and the `safety` study (issue 11, docs/history.md)."""

import csv
import json
import subprocess
import sys

import numpy as np
import pytest

from ibnlf_ros.core.kinematics import RRPKinematics
from ibnlf_ros.offline.safety import (
    FEASIBLE_FRACTION,
    disturbance_bound,
    draw_feasible,
    gravity_bound,
    run_study,
    with_limits,
)
from sim_plant.config import PlantConfig
from sim_plant.dynamics import RRPDynamics


@pytest.fixture(scope='module')
def tuned100(tuned):
    return with_limits(tuned, 100.0, (1e-4, 1e-3), 4.0, seed=3)


@pytest.mark.parametrize('payload', [0.0, 1.0])
def test_gravity_bound_is_the_max_over_the_box_by_brute_force(tuned100, payload):
    kc = tuned100.controller_params.kc
    g = np.linspace(-1.0, 1.0, 41)
    x = np.stack(np.meshgrid(g * kc[0], g * kc[1], g * kc[2], indexing='ij'), -1).reshape(-1, 3)
    l1 = PlantConfig(tuned100.plant).dynamics.l1
    x = x[x[:, 1] ** 2 + x[:, 2] ** 2 > l1 ** 2 * 1.000001]          # reachable
    dyn = RRPDynamics(PlantConfig(tuned100.plant).dynamics, payload)
    G = np.abs(dyn.gravity(RRPKinematics(l1).ik(x)))
    bound = gravity_bound(tuned100, np.array([payload]))[0]
    assert np.all(G.max(axis=0) <= bound + 1e-9), (G.max(axis=0), bound)
    # and it is tight: G2 on the grid's corners, G3 only next to the unreachable cylinder
    assert G.max(axis=0)[1] == pytest.approx(bound[1], rel=0.01)
    assert G.max(axis=0)[2] >= 0.85 * bound[2]
    assert bound[0] == 0.0


def test_the_draws_stay_inside_the_feasible_set(tuned100):
    d = draw_feasible(tuned100, 200, seed=5)
    kc, lim = tuned100.controller_params.kc, tuned100.controller_params.effort_limit
    assert np.all(np.abs(d['x0']) <= 0.9 * kc)
    assert np.all((0.0 <= d['payload']) & (d['payload'] <= 1.0))
    load = np.abs(d['d']) + gravity_bound(tuned100, d['payload'])
    assert np.all(load <= FEASIBLE_FRACTION * lim + 1e-9)
    assert np.allclose(d['bound'], disturbance_bound(tuned100, d['payload']))
    assert set(d['kind']) == {'constant', 'step'}


def test_a_seeded_monte_carlo_inside_the_feasible_set_never_leaves_the_box(tuned100):
    """On the C engine (held to the numpy path on these draws, noise and disturbances by
    test_c_engine.py): the promise is the law's, on either implementation."""
    draws, res = run_study(tuned100, 16, seed=11, batch=16, compiled=True)
    assert np.all(res['violations'] == 0), (res['violations'], res['max_abs_x_over_kc'].max())
    assert np.max(res['max_abs_x_over_kc']) < 1.0
    assert np.all(res['peak_tau'] <= 100.0)
    assert np.all(np.isfinite(res['max_weight_norms']))


def test_safety_command_writes_runs_summary_and_figure(tmp_path):
    out = tmp_path / 'study'
    res = subprocess.run([sys.executable, '-m', 'ibnlf_ros.offline.safety', 'tuned', '--runs', '6',
                          '--duration', '1.5', '--sweep-runs', '1', '--sweep-duration', '1.2',
                          '--out', str(out)], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    assert '%' in res.stderr and 'feasible set' in res.stderr            # progress bar
    s = json.loads((out / 'summary.json').read_text())
    assert s['feasible']['runs'] == 6 and s['feasible']['runs_with_violations'] == 0
    assert s['effort_limit'] == [100.0, 100.0, 100.0]
    assert [r['load_ratio'] for r in s['sweep']][:2] == [0.6, 0.65]
    rows = list(csv.DictReader(open(out / 'runs.csv')))
    assert sum(r['set'] == 'feasible' for r in rows) == 6
    assert sum(r['set'] == 'sweep' for r in rows) == len(s['sweep'])
    assert (out / 'figure.png').read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'


def test_safety_command_refuses_bad_arguments(tmp_path):
    res = subprocess.run([sys.executable, '-m', 'ibnlf_ros.offline.safety', 'tuned', '--runs', '0',
                          '--out', str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and '--runs must be >= 1, got 0' in res.stderr


def _close(a, b, tol=1e-9) -> bool:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return np.allclose(a, b, rtol=tol, atol=tol * max(1.0, float(np.max(np.abs(a)))))


def test_safety_compiled_agrees_with_the_numpy_path_on_general(tmp_path):
    """`safety general --compiled` (the C engine through driver.SAFETY) against the same
    command on the numpy path: the same draws, so the same outcome counts, and every
    metric of summary.json to 1e-9, the sweep's too; its most overloaded level leaves the
    box, so the counts are not trivially zero. The CSV rows (rounded by the writer) agree.
    general runs with adaptation_freeze brakes and adaptation_max_error 0.1 (test_c_engine
    and test_step_one show that both act there)."""
    from ibnlf_ros.offline import safety
    from ibnlf_ros.scenario import load_scenario
    assert load_scenario('general').controller_params.adaptation_freeze == 'brakes'
    args = ['general', '--runs', '3', '--duration', '0.6', '--seed', '4', '--batch', '16',
            '--sweep-runs', '1', '--sweep-duration', '1.6']      # level 1.2 leaves the box
    out = {}
    for engine in ('numpy', 'c'):
        d = tmp_path / engine
        rc = safety.main(args + ['--out', str(d)] + (['--compiled'] if engine == 'c' else []))
        assert rc == 0
        out[engine] = (json.loads((d / 'summary.json').read_text()),
                       list(csv.DictReader(open(d / 'runs.csv'))))
    (a, ra), (b, rb) = out['numpy'], out['c']
    assert (a['engine'], b['engine']) == ('numpy', 'c')
    fa, fb = a['feasible'], b['feasible']
    for k in ('runs', 'runs_with_violations', 'runs_diverged', 'total_violations', 'kinds'):
        assert fa[k] == fb[k], k
    for k in ('worst_abs_x_over_kc', 'max_load_ratio', 'peak_shortfall', 'median_rms_z_late',
              'worst_rms_z_late', 'max_weight_norm', 'peak_tau'):
        assert _close(fa[k], fb[k]), (k, fa[k], fb[k])
    assert len(a['sweep']) == len(b['sweep'])
    for sa, sb in zip(a['sweep'], b['sweep']):
        assert sa['violation_rate'] == sb['violation_rate'] and sa['diverged'] == sb['diverged']
        assert _close(sa['worst_abs_x_over_kc'], sb['worst_abs_x_over_kc']), (sa, sb)
        assert _close(sa['median_peak_shortfall'], sb['median_peak_shortfall']), (sa, sb)
    assert any(r['violation_rate'] > 0 for r in a['sweep'])      # some runs left the box
    assert len(ra) == len(rb)
    for x, y in zip(ra, rb):
        assert (x['set'], x['run'], x['kind'], x['violations']) == \
            (y['set'], y['run'], y['kind'], y['violations'])
        for k in ('max_abs_x_over_kc', 'rms_z_late', 'max_weight_norm', 'peak_shortfall'):
            assert abs(float(x[k]) - float(y[k])) <= 1e-4 * max(1.0, abs(float(x[k]))), (k, x, y)


def test_safety_compiled_refuses_what_the_engine_does_not_simulate(tmp_path, capsys):
    from ibnlf_ros.offline import safety
    rc = safety.main(['tuned', '--runs', '2', '--compiled', '--drop-every', '5', '--out',
                      str(tmp_path)])
    err = capsys.readouterr().err
    assert rc == 2
    assert ('--compiled: the compiled engine has no lost states or delays, got --drop-every 5 '
            '--delay-steps 0 (scenario tuned): run without --compiled') in err
    assert not (tmp_path / 'summary.json').exists()


# Four draws of `safety tuned --runs 1000 --seed 1` (runs 248, 279, 582, 924): every joint near
# its bound from t = 0, the NN untrained. They left the box (up to 17 kc) before tracking
# yielded to the brakes (saturation.yield_to_safety) and the brake planned with a true mass
# bound (safety_mass 5.5 kg, not 2.5): the tracking law cancelled the keep-out brake on the
# prismatic joint and pulled the arm through its singular cylinder, then into a face.
HEAVY_DRAWS = {
    'q0': np.array([[-2.097873, 1.800917, 0.590768], [0.954432, 1.389517, 0.629125],
                    [-2.003505, 1.465755, 1.247846], [-1.660205, 1.569315, 0.850798]]),
    'payload': np.array([0.2171, 0.7146, 0.4448, 0.5315]),
    'd': np.array([[78.15, 53.704, -61.46], [78.779, 41.911, -59.031],
                   [-74.076, -46.579, -57.611], [-53.995, -18.903, -64.642]]),
}


def test_loads_near_every_bound_from_t0_keep_the_box(tuned):
    """On the C engine, d acting from t = 0 on (a step that never ends)."""
    from ibnlf_ros.offline.engine.batch import simulate_batch_fast
    sc = with_limits(tuned, 100.0, (1e-4, 1e-3), 3.0, seed=1)
    load = np.abs(HEAVY_DRAWS['d']) + gravity_bound(sc, HEAVY_DRAWS['payload'])
    assert np.all(load <= FEASIBLE_FRACTION * 100.0)             # inside the promise
    assert np.all(load.max(axis=1) >= 0.7 * 100.0)               # and near its edge
    d = HEAVY_DRAWS['d']
    log = simulate_batch_fast(sc, HEAVY_DRAWS['q0'], np.zeros((4, 3)), HEAVY_DRAWS['payload'],
                              record=False, step_disturbance=(d, np.zeros(4), np.full(4, np.inf)),
                              engine='c')
    s = log['summary']
    assert np.all(s['violations'] == 0), s['max_abs_x_over_kc']
    assert np.all(s['peak_tau'] <= 100.0)


# The seven draws of `safety general --runs 1000 --seed S --compiled` (seed 0: runs 213, 356,
# 636; seed 1: 312, 910; seed 2: 509, 987) that left the box with adaptation_freeze limits, all
# constant from t = 0 (load ratios 0.56-0.80), crossing x1 = +-kc1 within the first second:
# Gamma = 2e4 on O(1) factors wound W up while the brakes acted (docs/safety.md).
GENERAL_CROSSED = {
    'q0': np.array([[-2.198365, 1.390381, 1.109365], [-2.841004, 1.748063, 0.823206],
                    [-2.533635, 1.819392, 0.715314], [-2.78057, 1.869003, 0.703159],
                    [-0.074462, 1.438518, 1.067305], [-2.349692, 1.573615, 0.705359],
                    [-3.285225, 1.427328, 0.506218]]),
    'payload': np.array([0.2061, 0.8296, 0.3488, 0.0121, 0.1915, 0.3338, 0.6294]),
    'd': np.array([[-7.587, -53.773, 66.56], [56.363, -46.241, -43.792],
                   [50.756, -53.368, 8.601], [54.801, -38.319, 5.064],
                   [79.697, -1.527, 22.892], [26.893, -51.945, 4.572],
                   [73.856, -14.688, 37.68]]),
}


def test_lattice_keeps_the_box_on_the_draws_that_left_it_only_with_adaptation_freeze_brakes():
    """general-lattice (general until 2026-12-25). The C engine, 1 s, noise: with
    adaptation_freeze limits the draws leave the box again (all seven with this noise seed, by
    up to 2.1 % of kc; at least five are asked for, as another noise draw keeps the closest
    one inside), with brakes (its setting) none does, the closest at 0.981 kc."""
    import dataclasses

    from ibnlf_ros.offline.engine.batch import simulate_batch_fast
    from ibnlf_ros.scenario import load_scenario
    general = load_scenario('general-lattice')
    assert general.controller_params.adaptation_freeze == 'brakes'
    n = len(GENERAL_CROSSED['payload'])
    out = {}
    for mode in ('limits', 'brakes'):
        sc = with_limits(dataclasses.replace(general, controller=dict(
            general.controller, adaptation_freeze=mode)), 100.0, (1e-4, 1e-3), 1.0, seed=1)
        load = np.abs(GENERAL_CROSSED['d']) + gravity_bound(sc, GENERAL_CROSSED['payload'])
        assert np.all(load <= FEASIBLE_FRACTION * 100.0)            # inside the promise
        log = simulate_batch_fast(sc, GENERAL_CROSSED['q0'], np.zeros((n, 3)),
                                  GENERAL_CROSSED['payload'], record=False,
                                  step_disturbance=(GENERAL_CROSSED['d'], np.zeros(n),
                                                    np.full(n, np.inf)), engine='c')
        out[mode] = log['summary']
    assert np.count_nonzero(out['limits']['violations']) >= 5, out['limits']['violations']
    assert np.all(out['brakes']['violations'] == 0), out['brakes']['max_abs_x_over_kc']
    assert np.max(out['brakes']['max_abs_x_over_kc']) < 0.99


# nine draws of `safety general --runs 200 --seed 2` (runs 5, 24, 83, 100, 109, 138, 143,
# 160, 182) that left the box with general's regressor basis before adaptation_max_error
# (docs/safety.md): heavily loaded, |d_1| 43-79 N
REGRESSOR_CROSSED = {
    'q0': np.array([[-3.878147, 1.634994, 0.760183], [-3.290876, 1.750747, 1.224856],
                    [-2.336425, 1.654086, 1.022148], [-2.735382, 1.346725, 0.43719],
                    [-1.877796, 1.768252, 1.115984], [-1.487507, 1.720189, 0.977823],
                    [-0.272537, 1.84238, 0.764442], [0.844004, 1.512176, 1.199289],
                    [-3.6469, 1.483293, 1.388721]]),
    'payload': np.array([0.829232, 0.013594, 0.944403, 0.253956, 0.958349, 0.632671,
                         0.414546, 0.981649, 0.403654]),
    'd': np.array([[-74.206323, -7.974148, 46.611863], [-69.993646, -38.168171, -42.316442],
                   [-43.183262, -3.995322, 59.549902], [60.970256, -39.03422, 65.311459],
                   [-59.108568, 6.638232, -6.979472], [-63.517283, -40.218124, 33.961593],
                   [77.092649, -20.999273, 62.650051], [-49.283728, -24.083245, 29.942053],
                   [-78.8468, -33.33916, 17.629524]]),
    't_on': np.array([1.156051, 0.0, 1.65802, 2.594461, 4.754521, 0.0, 0.969118, 0.0,
                      4.246338]),
    't_off': np.array([np.inf, np.inf, 2.879371, np.inf, np.inf, np.inf, np.inf, np.inf,
                       6.042492]),
}


def test_general_keeps_the_box_on_the_draws_that_left_it_only_with_adaptation_max_error():
    """general (the regressor basis). The C engine, 10 s, noise seed 6: with
    adaptation_max_error 0 (adapting at any error) four of the nine draws leave the box again,
    by up to 26 % of kc (at least two are asked for: runs near the bound are chaotic, and
    other noise seeds let 2-4 leave, runs 24 and 138 always), with general's 0.1 m none does,
    the closest at 0.977 kc."""
    import dataclasses

    from ibnlf_ros.offline.engine.batch import simulate_batch_fast
    from ibnlf_ros.scenario import load_scenario
    general = load_scenario('general')
    assert general.controller_params.adaptation_max_error == 0.1
    r = REGRESSOR_CROSSED
    n = len(r['payload'])
    out = {}
    for e in (0.0, 0.1):
        sc = with_limits(dataclasses.replace(general, controller=dict(
            general.controller, adaptation_max_error=e)), 100.0, (1e-4, 1e-3), 10.0, seed=6)
        load = np.abs(r['d']) + gravity_bound(sc, r['payload'])
        assert np.all(load <= FEASIBLE_FRACTION * 100.0)            # inside the promise
        out[e] = simulate_batch_fast(sc, r['q0'], np.zeros((n, 3)), r['payload'],
                                     record=False, engine='c',
                                     step_disturbance=(r['d'], r['t_on'], r['t_off']))['summary']
    assert np.count_nonzero(out[0.0]['violations']) >= 2, out[0.0]['max_abs_x_over_kc']
    assert np.all(out[0.1]['violations'] == 0), out[0.1]['max_abs_x_over_kc']
    assert np.max(out[0.1]['max_abs_x_over_kc']) < 0.99
