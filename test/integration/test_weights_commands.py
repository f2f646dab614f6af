"""Learned weights through `simulate` as a user runs it: --weights-out, then --weights-in on
both engines (the warm-started run starts with exactly the saved weights, and the engines
agree from there), a file of another preset refused naming the difference, the scenario's
weights_file, and the warm-start measurement on a small suite."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import yaml
from repo import ROOT

from ibnlf_ros.core.weights import read_weights
from ibnlf_ros.offline.simulate import scenario_weights_identity, simulate
from ibnlf_ros.scenario import load_scenario


def _simulate(tmp_path, *args, engine='numpy', cache=None):
    env = dict(os.environ)
    env['PYTHONPATH'] = os.pathsep.join([str(ROOT), env.get('PYTHONPATH', '')])
    if cache is not None:
        env['IBNLF_CACHE_DIR'] = str(cache)
    return subprocess.run([sys.executable, '-m', 'ibnlf_ros.offline.simulate', *args,
                           '--engine', engine, '--no-figure'],
                          capture_output=True, text=True, timeout=600, env=env, cwd=tmp_path)


@pytest.fixture(scope='module')
def learned(tmp_path_factory):
    """`simulate tuned --duration 1 --weights-out w.npz` (numpy)."""
    tmp = tmp_path_factory.mktemp('learned')
    r = _simulate(tmp, 'tuned', '--duration', '1', '--out', 'first', '--weights-out', 'w.npz')
    assert r.returncode == 0, r.stderr
    assert 'wrote the final weights to w.npz' in r.stderr
    return tmp


@pytest.mark.numeric
def test_weights_out_holds_the_final_weights_of_the_run(learned):
    run = np.load(learned / 'first' / 'run.npz')
    w = read_weights(learned / 'w.npz', scenario_weights_identity(load_scenario('tuned')))
    # the last sample's |W_i| is that of the weights the run ended with: the last sample
    # took its Euler step before computing the command, and none follows it
    assert np.allclose(np.linalg.norm(w.W, axis=1), run['weight_norms'][-1], rtol=1e-12)
    assert np.allclose(w.p_hat, run['p_hat'][-1], rtol=1e-12)
    assert np.linalg.norm(w.W) > 1.0
    assert w.info['scenario'] == 'tuned' and w.info['engine'] == 'numpy'


@pytest.mark.numeric
@pytest.mark.parametrize('engine', ['numpy', 'c'])
def test_a_warm_started_run_starts_with_the_saved_weights(learned, engine, tmp_path):
    saved = read_weights(learned / 'w.npz')
    r = _simulate(learned, 'tuned', '--duration', '0.5', '--out', f'warm-{engine}',
                  '--weights-in', 'w.npz', '--weights-out', f'again-{engine}.npz',
                  engine=engine, cache=tmp_path)
    assert r.returncode == 0, r.stderr
    assert 'starting from the weights in w.npz' in r.stderr
    assert f'engine {engine}' in r.stderr
    run = np.load(learned / f'warm-{engine}' / 'run.npz')
    # the first sample takes no adaptation step (dt = 0): its |W_i| and p_hat are the file's
    assert np.allclose(run['weight_norms'][0], np.linalg.norm(saved.W, axis=1), rtol=1e-12)
    assert np.array_equal(run['p_hat'][0], saved.p_hat)
    cold = np.load(learned / 'first' / 'run.npz')
    assert np.all(cold['weight_norms'][0] == 0.0)
    again = read_weights(learned / f'again-{engine}.npz')
    assert again.info['weights_in'] == 'w.npz'


@pytest.mark.numeric
def test_the_engines_agree_from_a_warm_start(learned):
    saved = read_weights(learned / 'w.npz')
    sc = load_scenario('tuned', 1.0)
    a = simulate(sc, engine='numpy', weights=(saved.W, saved.p_hat), keep_weights=True)
    b = simulate(sc, engine='c', weights=(saved.W, saved.p_hat), keep_weights=True)
    for k in ('x', 'tau', 'weight_norms', 'p_hat'):
        assert np.allclose(a[k], b[k], rtol=0, atol=1e-9 * max(1.0, np.abs(a[k]).max())), k
    for k in ('W', 'p_hat'):
        fa, fb = a['final_weights'][k], b['final_weights'][k]
        assert np.allclose(fa, fb, rtol=0, atol=1e-9 * max(1.0, np.abs(fa).max())), k


def test_another_presets_file_is_refused_naming_the_difference(learned, tmp_path):
    r = _simulate(tmp_path, 'general', '--duration', '0.1', '--out', 'o', '--weights-in',
                  str(learned / 'w.npz'))
    assert r.returncode == 2
    assert 'belongs to another controller, not loaded' in r.stderr
    assert 'basis.basis: file "rbf", expected "regressor_shared"' in r.stderr
    assert not (tmp_path / 'o').exists()                 # nothing ran
    r = _simulate(tmp_path, 'tuned', '--duration', '0.1', '--out', 'o', '--weights-in',
                  str(learned / 'first' / 'run.npz'))
    assert r.returncode == 2 and 'not an ibnlf_ros weights file' in r.stderr


def test_the_scenarios_weights_file_is_the_default_start(learned, tmp_path):
    doc = yaml.safe_load(load_scenario('tuned').path.read_text())
    doc['ibnlf_controller']['ros__parameters']['weights_file'] = str(learned / 'w.npz')
    (tmp_path / 'mine.yaml').write_text(yaml.safe_dump(doc))
    r = _simulate(tmp_path, 'mine.yaml', '--duration', '0.01', '--out', 'o')
    assert r.returncode == 0, r.stderr
    assert f'starting from the weights in {learned / "w.npz"}' in r.stderr
    saved = read_weights(learned / 'w.npz')
    run = np.load(tmp_path / 'o' / 'run.npz')
    assert np.allclose(run['weight_norms'][0], np.linalg.norm(saved.W, axis=1), rtol=1e-12)


def test_warmstart_prints_the_comparison_as_json(tmp_path):
    """Two references of the suite, a 2 s learning run, a 1 s window: the command's JSON."""
    r = subprocess.run([sys.executable, '-m', 'ibnlf_ros.offline.warmstart', 'tuned',
                        '--kinds', 'circle,tour', '--learn', '2', '--window', '1',
                        '--save-dir', str(tmp_path)], capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr
    t = json.loads(r.stdout)
    assert t['references'] == ['circle-1.0', 'tour-1.0'] and t['pairs_total'] == 2
    for p in t['pairs']:
        assert p['learned_on'] != p['reference']
        assert p['ratio'] == pytest.approx(p['rms_warm'] / p['rms_zero'], rel=1e-12)
        assert p['rms_zero'] == t['rms_zero'][p['reference']]
    assert t['target_met'] == (t['ratio_worst'] <= 0.5)
    w = read_weights(tmp_path / 'circle-1.0.weights.npz',
                     scenario_weights_identity(load_scenario('tuned')))
    assert w.info['reference'] == 'circle-1.0'


def test_warmstart_set_measures_a_variant_of_the_preset(tmp_path):
    """--set overrides controller parameters: the table records them and the weights files
    belong to the variant's basis (the preset's own identity refuses them)."""
    from ibnlf_ros.core.weights import WeightsMismatchError
    from ibnlf_ros.offline.warmstart import with_settings
    r = subprocess.run([sys.executable, '-m', 'ibnlf_ros.offline.warmstart', 'general-lattice',
                        '--kinds', 'circle,tour', '--learn', '1', '--window', '0.5',
                        '--set', 'nn.basis=regressor_shared', '--set', 'gamma=[500,500,500]',
                        '--save-dir', str(tmp_path)], capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr
    t = json.loads(r.stdout)
    assert t['settings']['basis'] == 'regressor_shared' and t['settings']['features'] == 11
    assert t['settings']['gamma'] == [500.0] * 3 and t['pairs_total'] == 2
    variant = with_settings(load_scenario('general-lattice'), ['nn.basis=regressor_shared'])
    w = read_weights(tmp_path / 'tour-1.0.weights.npz', scenario_weights_identity(variant))
    np.testing.assert_array_equal(w.W[0], w.W[1])          # one theta for every axis
    with pytest.raises(WeightsMismatchError, match='basis.basis'):
        read_weights(tmp_path / 'tour-1.0.weights.npz',
                     scenario_weights_identity(load_scenario('general-lattice')))
    bad = subprocess.run([sys.executable, '-m', 'ibnlf_ros.offline.warmstart', 'general-lattice',
                          '--set', 'nn.basis=lattice'], capture_output=True, text=True,
                         timeout=120)
    assert bad.returncode != 0 and "'lattice'" in bad.stderr and 'nn.basis' in bad.stderr
    with pytest.raises(ValueError, match='KEY=VALUE'):
        with_settings(load_scenario('general-lattice'), ['gamma'])
