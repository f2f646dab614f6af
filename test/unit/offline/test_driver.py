"""The one run summary (offline.summary) and the one study driver (offline.driver)."""

import ast
import dataclasses
import io
from pathlib import Path

import numpy as np
import pytest

from ibnlf_ros.offline import driver, summary
from ibnlf_ros.offline.draws import draw_feasible, step_disturbance, with_limits
from ibnlf_ros.offline.progress import ChunkBar, ProgressBar, bar, sim_time_printer
from ibnlf_ros.offline.simulate import simulate_batch
from ibnlf_ros.offline.study import StudySpec
from ibnlf_ros.offline.summary import FIGURES, KEYS, RunSummary, concatenate, figures

OFFLINE = Path(__file__).resolve().parents[1] / 'ibnlf_ros' / 'offline'


@pytest.fixture(scope='module')
def limited(paper):
    """paper under 30 N m limits, no noise, 0.2 s: the true and measured positions agree."""
    return with_limits(paper, 30.0, (0.0, 0.0), 0.2)


@pytest.fixture(scope='module')
def draws(limited):
    return draw_feasible(limited.with_duration(1.0), 3, seed=4)


def _direct_figures(log, dt):
    """The figures from the recorded series, by their definitions."""
    z2 = np.sum(log['z'] ** 2, axis=2)                      # (K, N)
    t = log['t']
    late = t >= t[-1] - 4.0
    ratio = np.abs(log['x'] - log['box_center']) / log['kc']
    tau = log['tau']
    return {
        'rms_z': np.sqrt(np.mean(z2, axis=0)),
        'rms_z_late': np.sqrt(np.mean(z2[late], axis=0)),
        'max_z': np.sqrt(np.max(z2, axis=0)),
        'violations': np.count_nonzero(np.any(ratio >= 1.0, axis=2), axis=0),
        'min_margin': 1.0 - np.max(ratio, axis=(0, 2)),
        'peak_tau': np.max(np.abs(tau), axis=(0, 2)),
        'rms_tau': np.sqrt(np.mean(np.sum(tau ** 2, axis=2), axis=0)),
        # pd: saturated is "asked for more than the limit", what limited_samples counts
        'saturation_time': np.count_nonzero(log['saturated'], axis=0) * dt,
    }


@pytest.mark.parametrize('law', ['pd', 'iblf'])
def test_figures_of_the_summary_are_those_of_the_recorded_log(limited, draws, law):
    sl = slice(0, 3)
    log = simulate_batch(limited, draws['q0'][sl], np.zeros((3, 3)), draws['payload'][sl],
                         disturbance=step_disturbance(draws['d'], draws['t_on'],
                                                      draws['t_off']), law=law)
    dt = 0.001
    got, want = figures(log['summary'], dt), _direct_figures(log, dt)
    assert list(got) == list(FIGURES)
    for k in FIGURES:
        if k == 'saturation_time' and law != 'pd':
            continue
        assert np.allclose(got[k], want[k], rtol=1e-12, atol=0), (k, got[k], want[k])
    if law == 'pd':
        assert np.all(got['saturation_time'] > 0)          # the limits acted: it is tested
    s = log['summary']
    assert np.array_equal(s['peak_tau'], np.max(np.abs(log['tau']), axis=0))
    assert np.array_equal(s['peak_shortfall'], np.max(log['shortfall'], axis=0))
    assert np.array_equal(s['max_weight_norms'], np.max(log['weight_norms'], axis=0))
    assert np.array_equal(s['samples'], np.full(3, log['t'].size))


def test_the_accumulator_late_window_counts_and_peaks():
    acc = RunSummary(2, 3, late_from=0.5)
    rng = np.random.default_rng(0)
    zs, taus = rng.normal(size=(4, 2, 3)), rng.normal(size=(4, 2, 3))
    ratios = np.abs(rng.normal(size=(4, 2, 3)))
    limited = np.array([[True, False], [False, False], [True, True], [False, True]])
    for k, t in enumerate((0.0, 0.25, 0.5, 0.75)):
        acc.update(t, zs[k], taus[k], ratios[k], np.abs(taus[k]) * 0.5, np.abs(zs[k]),
                   limited[k])
    s = acc.finalise(extra_key='kept')
    assert list(s) == list(KEYS) + ['extra_key'] and s['extra_key'] == 'kept'
    assert s['late_samples'] == 2
    assert np.allclose(s['sum_sq_z_late'], np.sum(zs[2:] ** 2, axis=0), rtol=1e-15)
    assert np.allclose(s['sum_sq_z'], np.sum(zs ** 2, axis=(0, 2)), rtol=1e-15)
    assert np.array_equal(s['limited_samples'], [2, 2]) and np.array_equal(s['samples'], [4, 4])
    assert np.array_equal(s['violations'], np.count_nonzero(np.any(ratios >= 1, 2), axis=0))
    assert np.array_equal(s['max_abs_x_over_kc'], ratios.max(axis=0))
    f = figures(s, 0.1)
    assert np.allclose(f['saturation_time'], [0.2, 0.2])
    assert np.allclose(f['rms_z_late'], np.sqrt(np.mean(np.sum(zs[2:] ** 2, 2), 0)))


def test_the_engine_layout_maps_to_the_same_keys():
    n = 2
    sums, peaks = np.arange(12.0).reshape(2, n, 3), 100 + np.arange(36.0).reshape(6, n, 3)
    counts = np.array([[1, 2], [3, 4]], dtype=np.int64)
    s = RunSummary.from_engine(sums, peaks, counts, late_samples=7, samples=9).finalise()
    assert list(s) == list(KEYS)
    assert np.array_equal(s['violations'], [1, 2]) and np.array_equal(s['limited_samples'],
                                                                       [3, 4])
    assert np.array_equal(s['max_abs_x_over_kc'], peaks[0])
    assert np.array_equal(s['peak_tau'], peaks[1]) and np.array_equal(s['peak_shortfall'],
                                                                       peaks[2])
    assert np.array_equal(s['max_weight_norms'], peaks[3])
    assert np.array_equal(s['max_norm_z'], peaks[4, :, 0])
    assert np.array_equal(s['sum_sq_z_late'], sums[0])
    assert np.array_equal(s['sum_sq_z'], sums[1, :, 0])
    assert np.array_equal(s['sum_sq_tau'], sums[1, :, 1])
    assert s['late_samples'] == 7 and np.array_equal(s['samples'], [9, 9])


def test_concatenate_joins_chunks_and_keeps_the_late_count():
    a = RunSummary(2, 3, 0.0).finalise(diverged=np.array([False, True]))
    b = RunSummary(1, 3, 0.0).finalise(diverged=np.array([False]))
    a['late_samples'] = b['late_samples'] = 5
    c = concatenate([a, b])
    assert c['late_samples'] == 5 and c['peak_tau'].shape == (3, 3)
    assert c['diverged'].tolist() == [False, True, False]


def test_run_settings_chunks_and_the_study_spec():
    s = driver.RunSettings(chunk=2)
    assert s.chunks(5) == 3 and s.runs_of(2, 5) == slice(4, 5)
    whole = driver.RunSettings()
    assert whole.chunks(5) == 1 and whole.runs_of(0, 5) == slice(0, 5)
    spec = StudySpec('paper', runs=3, seed=5, chunk=2, duration=0.2, compiled=True)
    iblf, pd = spec.settings('iblf'), spec.settings('pd')
    assert iblf == dataclasses.replace(driver.STUDY, chunk=2, law='iblf', noise_seed=5,
                                       compiled=True)
    assert not pd.compiled and pd.law == 'pd' and pd.track_first and pd.timing
    assert driver.MONTECARLO.record and not driver.MONTECARLO.disturb
    assert not driver.MONTECARLO.freeze_diverged and driver.SAFETY.freeze_diverged


def test_simulate_chunk_is_simulate_batch_with_its_settings(limited, draws):
    """A chunk under the study's settings: the draws' disturbance, the noise seed of the chunk,
    run 0 tracked; the same numbers as simulate_batch called by hand."""
    noisy = with_limits(limited, 30.0, (1e-4, 1e-3), 0.2, seed=9)
    settings = dataclasses.replace(driver.STUDY, chunk=2, noise_seed=3)
    got = driver.simulate_chunk(noisy, draws, settings, index=1)['summary']
    plant = dict(noisy.plant, noise_seed=3 * driver.NOISE_SEED_STRIDE + 1)
    sc = type(noisy)(noisy.name, noisy.path, noisy.duration, noisy.controller, plant,
                     noisy.reference)
    sl = slice(2, 3)
    want = simulate_batch(sc, draws['q0'][sl], np.zeros((1, 3)), draws['payload'][sl],
                          record=False, timing=True, freeze_diverged=True,
                          disturbance=step_disturbance(draws['d'][sl], draws['t_on'][sl],
                                                       draws['t_off'][sl]))['summary']
    assert 'track_x' not in got                        # only chunk 0 tracks its run 0
    for k in KEYS + ('diverged',):
        assert np.array_equal(got[k], want[k]), k


def test_run_chunks_labels_every_chunk_and_montecarlo_keeps_the_scenario_disturbance(
        limited, draws):
    labels = []
    logs = driver.run_chunks(limited, draws, driver.RunSettings(chunk=2), 'feasible set',
                             progress=lambda label: labels.append(label))
    assert labels == ['feasible set runs 1-2 of 3', 'feasible set runs 3-3 of 3']
    assert [log['summary']['samples'].size for log in logs] == [2, 1]
    # montecarlo: no d in the draws, every series recorded, the scenario's own disturbance
    pushed = dataclasses.replace(limited, plant=dict(limited.plant, disturbance=[0, 0, 25.0],
                                                      disturbance_start=0.0))
    mc = {'q0': draws['q0'][:1], 'payload': draws['payload'][:1]}
    log = driver.simulate_chunk(pushed, mc, driver.MONTECARLO)
    ref = simulate_batch(pushed, draws['q0'][:1], np.zeros((1, 3)), draws['payload'][:1])
    assert log['x'].shape == (201, 1, 3) and np.array_equal(log['x'], ref['x'])
    quiet = driver.simulate_chunk(limited, mc, driver.MONTECARLO)
    assert not np.array_equal(log['x'], quiet['x'])         # the 25 N acted


def test_the_progress_lines():
    s = io.StringIO()
    cb = ChunkBar(s, total=2.0)('sweep runs 1-2 of 2')
    cb(2.0)
    assert s.getvalue() == f'\r  sweep runs 1-2 of 2: {"[" + "#" * 30 + "]"} 100.0 %\n'
    assert bar(0.5, 4) == '[##..]'
    s = io.StringIO()
    p = ProgressBar(s, 2, 1.0)
    p.chunk('iblf runs 1-2')
    p.finish_chunk()
    p.finish_chunk()
    assert s.getvalue().endswith(f'] 100.0 % chunk 2/2 {"iblf runs 1-2":24}\n')
    s = io.StringIO()
    sim_time_printer(s, 0.5)(0.5)
    assert s.getvalue() == '\r  sim time   0.500 / 0.500 s (100.0 %)\n'


def test_no_private_name_is_imported_across_the_offline_modules():
    bad = []
    for path in sorted(OFFLINE.rglob('*.py')):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and (node.level or (node.module or '')
                                                     .startswith('ibnlf_ros.offline')):
                bad += [f'{path.name}: {a.name}' for a in node.names if a.name.startswith('_')]
    assert not bad, bad
    assert summary.__doc__.splitlines()[0] and driver.__doc__.splitlines()[0]


def test_short_safety_runs_draw_as_a_1_s_run_and_a_sweep_needs_its_onset(limited, tmp_path):
    """draw_feasible draws step times in [0.5, 0.6 T] s: for T < 1 s as for T = 1 s (numpy
    refused 0.6 T < 0.5 s with a traceback); the sweep's disturbance starts at 1 s, so a
    sweep no longer than that is refused by name before anything runs."""
    from ibnlf_ros.offline import safety
    a, b = draw_feasible(limited, 3, seed=4), draw_feasible(limited.with_duration(1.0), 3, seed=4)
    for k in a:
        assert np.array_equal(a[k], b[k]), k
    err = io.StringIO()
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr('sys.stderr', err)
        assert safety.main(['tuned', '--duration', '0.3', '--sweep-duration', '0.5',
                            '--out', str(tmp_path / 's')]) == 2
        assert safety.main(['tuned', '--sweep-runs', '0', '--out', str(tmp_path / 's')]) == 2
    assert "--sweep-duration must be > 1 s, the time the sweep's disturbance starts, got 0.5" \
        in err.getvalue()
    assert '--sweep-runs must be >= 1, got 0' in err.getvalue()
    assert not (tmp_path / 's').exists()
