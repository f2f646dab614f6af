"""Closed-loop simulations asserting the paper's claims, and that `tuned` learns."""

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest

from ibnlf_ros.core.metrics import METRIC_KEYS
from ibnlf_ros.offline.engine.batch import simulate_batch_fast
from ibnlf_ros.offline.montecarlo import run_montecarlo
from ibnlf_ros.offline.safety import with_limits
from ibnlf_ros.offline.simulate import metrics_of, simulate
from ibnlf_ros.scenario import load_scenario


@pytest.fixture(scope='module')
def paper_run(paper):
    return simulate(paper)


def test_paper_never_leaves_the_box(paper, paper_run):
    m = metrics_of(paper, paper_run)
    assert m['violations'] == 0
    assert np.all(np.array(m['max_abs_x_over_kc']) < 1.0)
    assert np.count_nonzero(paper_run['violation']) == 0


def test_paper_error_settles_to_a_small_bounded_band(paper, paper_run):
    z = paper_run['z']
    t = paper_run['t']
    late = t >= 6.0
    # from |z| up to 1.6 m at the start to a band of a few cm, and no growth within the band
    assert np.max(np.abs(z[t < 0.1])) > 1.0
    assert np.all(np.max(np.abs(z[late]), axis=0) < [0.03, 0.2, 0.2])
    first, second = np.abs(z[(t >= 6) & (t < 8)]), np.abs(z[t >= 8])
    assert np.all(second.max(axis=0) <= 1.1 * first.max(axis=0))


def test_paper_weights_stay_bounded_and_torque_matches_spec(paper, paper_run):
    m = metrics_of(paper, paper_run)
    assert m['weights_bounded']
    assert np.all(np.isfinite(paper_run['weight_norms']))
    assert max(m['peak_tau']) == pytest.approx(57, abs=1.5)      # docs/scenarios.md: about 57


@pytest.mark.slow
def test_tuned_cuts_late_rms_by_50x_against_paper_on_20s(paper, tuned):
    """On the C engine (held to the numpy path to 1e-9 by test_c_engine.py): a property of
    the law, 40 s of simulation in a fraction of a second."""
    p20, t20 = paper.with_duration(20.0), tuned.with_duration(20.0)
    mp_ = metrics_of(p20, simulate(p20, engine='c'))
    mt = metrics_of(t20, simulate(t20, engine='c'))
    assert mt['violations'] == 0
    assert mp_['rms_z_total'] / mt['rms_z_total'] >= 50.0
    assert np.all(np.array(mp_['rms_z']) / np.array(mt['rms_z']) >= 50.0)
    assert mt['weights_bounded']
    # learning shows: the weights grew far beyond the literal preset's
    assert min(mt['final_weight_norms']) > 10 * max(mp_['final_weight_norms'])


@pytest.mark.slow
def test_montecarlo_random_starts_and_payloads_never_violate(tuned):
    # on the C engine (equal to numpy to 1e-9); the numpy path's Monte Carlo is test_driver's
    r = run_montecarlo(tuned.with_duration(10.0), n=20, seed=1, max_payload=0.5, compiled=True)
    assert len(r['violations']) == 20
    assert np.all(r['violations'] == 0), r['violations']
    assert np.all(r['max_abs_x_over_kc'] < 1.0)
    assert r['payload'].max() <= 0.5 and r['payload'].min() >= 0.0


def test_simulate_command_writes_the_contract(tmp_path):
    out = tmp_path / 'sim'
    res = subprocess.run([sys.executable, '-m', 'ibnlf_ros.offline.simulate', 'paper', '--out',
                          str(out), '--duration', '1.5'], capture_output=True, text=True,
                         timeout=300)
    assert res.returncode == 0, res.stderr
    assert 'RMS z (window)' in res.stdout and 'sim time' in res.stderr
    m = json.loads((out / 'metrics.json').read_text())
    for key in METRIC_KEYS:
        assert key in m
    assert m['scenario'] == 'paper' and m['duration'] == pytest.approx(1.5)
    assert m['window'] == pytest.approx([0.0, 1.5])
    for key in ('rms_z', 'max_abs_z', 'max_abs_x_over_kc', 'min_barrier_margin', 'peak_tau',
                'rms_tau', 'final_weight_norms', 'settling_time'):
        assert len(m[key]) == 3
    png = (out / 'figure.png').read_bytes()
    assert png[:8] == b'\x89PNG\r\n\x1a\n' and len(png) > 20000


def test_simulate_refuses_an_unknown_scenario(tmp_path):
    res = subprocess.run([sys.executable, '-m', 'ibnlf_ros.offline.simulate', 'nope', '--out',
                          str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert res.returncode == 2
    assert "unknown scenario 'nope': expected one of [" in res.stderr
    assert "'paper'" in res.stderr and "'tuned'" in res.stderr


# -- the box under actuator limits (issue 11, docs/history.md) ------------------------------------

# metrics of the paper preset before the saturation-aware law (commit 8c98301, AVX-512
# numpy kernels): limits of 1000 never clip, so the law must reproduce them. Not to the last
# bit: numpy picks its SIMD kernels for exp, sin and tanh by CPU (AVX-512 or AVX2), and those
# differ in the last ulp; the last digit of peak_tau[2] is ...196 on one and ...1954 on the
# other. The run does not amplify rounding: a relative perturbation of 1e-13 of q0 moves
# these figures by at most 2.4e-13 relative (measured), so 1e-12 relative is what the
# algorithm guarantees on any CPU, and a real change of the law moves them far more.
PAPER_10S = {
    'rms_z': [0.018943408970170883, 0.09489288217624667, 0.09728585237952779],
    'peak_tau': [56.84747297279457, 17.221571719034824, 50.26097998302196],
}
PAPER_10S_RTOL = 1e-12


@pytest.mark.numeric
def test_paper_metrics_are_those_of_the_law_without_limits(paper, paper_run):
    m = metrics_of(paper, paper_run)
    for key, want in PAPER_10S.items():
        np.testing.assert_allclose(m[key], want, rtol=PAPER_10S_RTOL, atol=0, err_msg=key)
    assert m['saturated_samples'] == 0 and m['peak_shortfall'] == [0.0, 0.0, 0.0]


def test_25N_on_the_prismatic_joint_within_limits_of_100_keeps_the_box():
    """On the C engine (held to the numpy path under limits, noise and disturbances by
    test_c_engine.py): a claim about the law, not about one of its two implementations."""
    # before: 9 samples outside (max |x3|/kc3 = 1.001); inside the feasibility condition
    sc = load_scenario('limits-25N')
    m = metrics_of(sc, simulate(sc, engine='c'))
    assert m['violations'] == 0, m['max_abs_x_over_kc']
    assert max(m['max_abs_x_over_kc']) < 0.99
    assert max(m['peak_tau']) <= 100.0


def test_90N_outside_the_condition_still_keeps_the_box():
    """On the C engine, as the 25 N run."""
    # before: runaway to max |x|/kc = [13.6, 3.4, 26.2]; 90 + 9.8 N > 0.8 * 100 N, so not
    # promised, but within the static limit: the brakes now hold it, reporting a shortfall
    sc = load_scenario('limits-90N')
    m = metrics_of(sc, simulate(dataclasses.replace(sc, duration=4.0), engine='c'))
    assert m['violations'] == 0, m['max_abs_x_over_kc']
    assert max(m['peak_shortfall']) > 0.0 and max(m['peak_tau']) <= 100.0


def test_110N_beyond_the_limit_leaves_the_box_is_reported_with_exit_4_and_pushed_back(tmp_path):
    """The command (on its default engine, C), then the push back on the C engine."""
    # 110 N outward on the prismatic joint against a limit of 100: no law can hold it
    res = subprocess.run([sys.executable, '-m', 'ibnlf_ros.offline.simulate', 'limits-110N',
                          '--out', str(tmp_path), '--duration', '3'], capture_output=True,
                         text=True, timeout=300)
    assert res.returncode == 4, (res.returncode, res.stdout[-2000:], res.stderr[-2000:])
    assert 'LEFT THE BOX' in res.stdout and 'LEFT THE BOX' in res.stderr
    assert 'the actuators could not hold it' in res.stdout
    m = json.loads((tmp_path / 'metrics.json').read_text())
    assert m['violations'] > 0 and max(m['peak_shortfall']) > 0.0
    # outside, the push back gives the prismatic joint its whole limit, inwards, every sample
    log = simulate_batch_fast(dataclasses.replace(load_scenario('limits-110N'), duration=2.0),
                              engine='c')
    out = log['violation'][:, 0]
    assert out.any()
    assert np.all(log['tau'][out, 0, 2] == -100.0), np.unique(log['tau'][out, 0, 2])


def test_weights_freeze_while_saturated_and_the_run_recovers_after(tuned):
    """On the C engine: the disturbance as the studies' step (d while 1 <= t < 4, what
    ``draws.step_disturbance`` gives the numpy path; test_c_engine.py holds the two to 1e-9,
    saturation flags sample by sample)."""
    # 95 N outward on the prismatic joint for 3 s: tracking saturated most of that time
    sc = with_limits(tuned, 100.0, (0.0, 0.0), 12.0)
    d = np.array([[0.0, 0.0, 95.0]])
    log = simulate_batch_fast(sc, step_disturbance=(d, np.array([1.0]), np.array([4.0])),
                              engine='c')
    t, sat = log['t'], log['saturated'][:, 0]
    wn = log['weight_norms'][:, 0]
    on = (t >= 1.0) & (t < 4.0)
    assert np.mean(sat[on]) > 0.5
    # no adaptation step integrates a saturated sample's derivative (anti-windup)
    k = np.flatnonzero(sat[:-1])
    assert np.array_equal(wn[k + 1], wn[k])
    assert np.all(np.isfinite(wn)) and np.max(wn) < 3.0 * np.max(wn[t < 1.0])
    # held and recovered: inside the box throughout, tracking back within 3 cm 6 s after the
    # disturbance ends (the wall zone, which asks for all the effort there is, holds the
    # arm longer than the paper's law would), weights bounded by the criterion of
    # metrics.json (late max <= 1.5 x the earlier max)
    assert log['summary']['violations'][0] == 0
    late = t >= 10.0
    assert np.all(np.sqrt(np.mean(log['z'][late, 0] ** 2, axis=0)) < 0.03)
    assert np.all(wn[late].max(axis=0) <= 1.5 * wn[~late].max(axis=0))
