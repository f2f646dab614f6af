"""The study command: the same draws for every law, reproducible, resumable, its outputs."""

import csv
import json
import subprocess
import sys

import numpy as np
import pytest

from ibnlf_ros.offline import study
from ibnlf_ros.offline.study import StudySpec, cvar, run_chunk, run_study, study_scenario

# tiny: 3 runs in chunks of 2, 0.2 s each, so the whole file costs seconds
SPEC = StudySpec('paper', runs=3, seed=5, chunk=2, duration=0.2)
LAWS = ['iblf', 'pd']


@pytest.fixture(scope='module')
def reference(tmp_path_factory):
    """One local study of SPEC, the reference the other runs are compared with."""
    out = tmp_path_factory.mktemp('reference')
    return out, run_study(SPEC, LAWS, out)


def test_cvar_is_the_mean_of_the_worst_half():
    assert cvar([1.0, 5.0, 2.0, 4.0]) == 4.5
    assert cvar([1.0, 5.0, 2.0]) == 3.5              # ceil(1.5) = 2 worst values
    assert cvar([3.0], 0.5) == 3.0


def test_every_law_sees_the_same_draws_and_noise(tmp_path):
    """The plant of a chunk is the same for every law: with zero effort from a law that
    commands nothing (a limit of 1e-9 clips every law to zero) all laws give one motion."""
    spec = StudySpec('paper', runs=2, seed=1, chunk=2, duration=0.2, limit=1e-9)
    tracks = [run_chunk(spec, law, 0)['track_x'] for law in ('iblf', 'nn', 'pd')]
    assert np.allclose(tracks[0], tracks[1], rtol=0, atol=1e-9)
    assert np.allclose(tracks[0], tracks[2], rtol=0, atol=1e-9)
    assert np.ptp(tracks[0][:, 0]) > 0.01                  # it falls: the plant did move
    sc = study_scenario(spec)
    draws = study._draws(spec, sc)
    kin = sc.controller_params
    assert np.all(np.abs(draws['x0']) < 0.9 * kin.kc)
    # the start of the tracked run is its drawn initial position (measured at rest)
    assert np.allclose(tracks[0][0], draws['x0'][0], atol=1e-9)


def test_study_writes_its_outputs_and_is_reproducible_from_the_seed(tmp_path, reference):
    laws = LAWS
    out_a, a = reference
    b = run_study(SPEC, laws, tmp_path / 'b')
    assert a['computed'] == b['computed'] == 4                    # 2 laws x 2 chunks
    for law in laws:
        for k in study.RUN_KEYS:
            assert np.array_equal(a['results'][law][k], b['results'][law][k]), (law, k)
    other = run_study(StudySpec('paper', runs=3, seed=6, chunk=2, duration=0.2), laws,
                      tmp_path / 'c')
    assert not np.array_equal(other['results']['iblf']['rms_z'], a['results']['iblf']['rms_z'])
    summary = study.write_outputs(out_a, SPEC, a['results'], {'wall_time': 0.0})
    rows = list(csv.DictReader(open(out_a / 'runs.csv')))
    assert [r['law'] for r in rows] == ['iblf'] * 3 + ['pd'] * 3
    r = a['results']['iblf']
    assert float(rows[1]['rms_z']) == r['rms_z'][1]
    m = summary['laws']['iblf']
    assert m['rms_z_cvar50'] == cvar(r['rms_z']) and m['runs'] == 3
    assert m['violation_rate'] == np.mean(r['violations'] > 0)
    assert m['min_margin_worst'] == r['min_margin'].min() <= 1.0
    assert json.loads((out_a / 'summary.json').read_text())['laws']['pd']['runs'] == 3
    table = (out_a / 'table.md').read_text()
    assert '| iblf |' in table and '| pd |' in table and 'CVaR' in table
    assert (out_a / 'figure.png').stat().st_size > 10_000


def test_metrics_of_a_run_against_its_definition():
    """rms_z, max_z and saturation time of the tracked run from its own trajectory."""
    spec = StudySpec('paper', runs=1, seed=2, chunk=1, duration=0.2, limit=30.0, noise=(0, 0))
    out = run_chunk(spec, 'pd', 0)
    z = np.linalg.norm(out['track_x'] - out['track_x_ref'], axis=1)
    # track_x is the true position; without noise the law's z is the same
    assert np.isclose(out['rms_z'][0], np.sqrt(np.mean(z ** 2)), rtol=1e-12)
    assert np.isclose(out['max_z'][0], z.max(), rtol=1e-12)
    assert out['saturation_time'][0] >= 0.0 and out['peak_tau'][0] <= 30.0 + 1e-12


def test_a_study_resumes_without_recomputing_finished_chunks(tmp_path, monkeypatch,
                                                            reference):
    laws = LAWS
    full = reference[1]
    out = tmp_path / 'run'
    calls = []
    real = study.run_chunk

    def interrupted(spec, law, index, progress=None):
        if len(calls) == 2:
            raise KeyboardInterrupt                      # the session ends mid-study
        calls.append((law, index))
        return real(spec, law, index, progress)

    monkeypatch.setattr(study, 'run_chunk', interrupted)
    with pytest.raises(KeyboardInterrupt):
        run_study(SPEC, laws, out)
    assert sorted(p.name for p in (out / 'chunks').iterdir()) == ['iblf-00000.npz',
                                                                   'iblf-00001.npz']
    calls.clear()
    monkeypatch.setattr(study, 'run_chunk', lambda *a, **k: (calls.append(a[1:3]),
                                                             real(*a, **k))[1])
    res = run_study(SPEC, laws, out)
    assert calls == [('pd', 0), ('pd', 1)] and res['computed'] == 2
    for law in laws:
        assert np.array_equal(res['results'][law]['rms_z'], full['results'][law]['rms_z'])
    calls.clear()
    run_study(SPEC, LAWS + ['ctc'], out)                        # a new law: only it runs
    assert calls == [('ctc', 0), ('ctc', 1)]
    with pytest.raises(ValueError, match=r"other settings.*'seed': \(5, 9\)"):
        run_study(StudySpec('paper', runs=3, seed=9, chunk=2, duration=0.2), laws, out)


def test_references_graze_and_waypoints_stay_inside_the_box():
    for ref in ('graze', 'waypoints'):
        sc = study_scenario(StudySpec('tuned', runs=1, duration=4.0, reference=ref))
        r = sc.make_reference()
        t = np.linspace(0.0, 4.0, 4001)
        x = np.array([r.sample(ti)[0] for ti in t]).reshape(-1, 3)
        kc = sc.controller_params.kc
        peak = np.max(np.abs(x), axis=0) / kc
        assert np.all(peak < 1.0)
        if ref == 'graze':
            assert np.allclose(peak, study.GRAZE, atol=1e-3)


def test_cli_runs_and_rejects_bad_arguments(tmp_path, capsys):
    cmd = [sys.executable, '-m', 'ibnlf_ros.offline.study', 'paper', '--runs', '2', '--chunk', '2',
           '--duration', '0.2', '--laws', 'iblf,pd', '--out', str(tmp_path / 's')]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert '| pd |' in r.stdout and '100.0 %' in r.stderr            # table and progress bar
    args = cmd[3:-4]
    assert study.main(args + ['--laws', 'iblf,lqr', '--out', str(tmp_path / 'x')]) == 2
    assert "got 'iblf,lqr'" in capsys.readouterr().err
    args[args.index('--runs') + 1] = '0'
    assert study.main(args + ['--out', str(tmp_path / 'y')]) == 2
    assert 'runs must be an integer >= 1, got 0' in capsys.readouterr().err


@pytest.fixture
def dask_cluster():
    """A Dask cluster of two worker processes, bound to 127.0.0.1 only; closed afterwards."""
    distributed = pytest.importorskip('distributed')
    cluster = distributed.LocalCluster(host='127.0.0.1', n_workers=2, threads_per_worker=1,
                                       processes=True, dashboard_address=None)
    try:
        yield cluster
    finally:
        cluster.close()


def test_dask_engine_gives_the_local_result(tmp_path, dask_cluster, reference):
    addr = dask_cluster.scheduler_address
    assert addr.startswith('tcp://127.0.0.1:')
    info = dask_cluster.scheduler_info['workers']
    assert len(info) == 2 and all(w.startswith('tcp://127.0.0.1:') for w in info)
    laws = LAWS
    local = reference[1]
    remote = run_study(SPEC, laws, tmp_path / 'dask', engine='dask', address=addr)
    assert remote['computed'] == 4
    for law in laws:
        for k in study.RUN_KEYS + ('track_x',):
            assert np.array_equal(local['results'][law][k], remote['results'][law][k]), k
    again = run_study(SPEC, laws, tmp_path / 'dask', engine='dask', address=addr)
    assert again['computed'] == 0                       # resumed: nothing sent
