"""study --reference suite: a seeded suite reference per run, each inside the box by the exact
check, and the learning table (law x reference: learning on, learning off, ctc), reproducible
from the seed and equal to each reference run on its own."""

import json
import subprocess
import sys

import numpy as np
import pytest

from ibnlf_ros.core.reference import check_inside, make_reference
from ibnlf_ros.offline import references, study
from ibnlf_ros.offline.study import StudySpec, run_learning, run_study, study_scenario

# 4 runs: one of each kind; 0.3 s each, so the file costs seconds of CPU
SPEC = StudySpec('tuned', runs=4, seed=3, chunk=4, duration=0.3, reference='suite',
                 learning=4)
LAWS = ['iblf', 'nn', 'pd']


@pytest.fixture(scope='module')
def learned(tmp_path_factory):
    out = tmp_path_factory.mktemp('suite')
    res = run_study(SPEC, LAWS, out)
    summary = study.write_outputs(out, SPEC, res['results'], {'wall_time': 0.0},
                                  res['learning'])
    return out, res, summary


@pytest.mark.slow
def test_every_suite_reference_passes_the_exact_box_check_and_keeps_off_the_axis():
    spec = StudySpec('tuned', runs=4, duration=20.0, reference='suite', learning=4)
    sc = study_scenario(spec)                       # checks each reference as it draws it
    kc = sc.controller_params.kc
    refs = study.run_references(spec)               # the first of each kind (seed 0)
    assert [n.split('-')[0] for n, _ in refs] == list(references.KINDS)
    for name, r in refs:
        ref = make_reference(dict(sc.reference, **r))
        check_inside(ref, references.INSIDE * kc, 0.0, 20.0)        # raises if outside
        x, _, _ = ref.sample(np.arange(0.0, 20.0, 1e-3))
        assert np.all(np.abs(x) < references.INSIDE * kc), name
        assert np.min(np.hypot(x[:, 1], x[:, 2])) >= references.R_MIN, name
        assert np.ptp(x[:, 1]) > 0.2 and np.ptp(x[:, 2]) > 0.2, name     # it moves
        if name.startswith(('3axis', 'tour')):
            assert np.ptp(x[:, 0]) > 0.05, name                        # x1 moves too


def test_suite_references_are_seeded_and_do_not_depend_on_the_run_count():
    a, b = references.for_runs(5, 8, 2.0), references.for_runs(5, 8, 2.0)
    assert a == b
    assert references.for_runs(5, 3, 2.0) == a[:3]
    assert references.for_runs(6, 8, 2.0) != a


@pytest.mark.slow
def test_each_run_of_the_study_tracks_its_own_suite_reference(learned):
    _, res, summary = learned
    refs = study.run_references(SPEC)
    assert list(summary['references']) == [n for n, _ in refs]
    t = res['results']['iblf']['track_t']
    xd, _, _ = make_reference(refs[0][1]).sample(t)        # run 0 is the tracked run
    assert np.allclose(res['results']['iblf']['track_x_ref'], xd, rtol=0, atol=1e-12)


@pytest.mark.slow
def test_the_learning_table_has_a_row_per_law_and_reference_with_off_and_ctc(learned):
    out, res, summary = learned
    rows = summary['learning']['rows']
    names = [n for n, _ in study.run_references(SPEC)]
    # the model-free laws of --laws, each on every reference; pd has no NN: no row
    assert [(r['law'], r['reference']) for r in rows] == \
        [(law, n) for law in ('iblf', 'nn') for n in names]
    cols = res['learning']['columns']
    assert sorted(cols) == ['ctc', 'iblf', 'iblf-off', 'nn', 'nn-off']
    for r in rows:
        for k in ('late_rms', 'late_rms_off', 'late_rms_ctc'):
            assert np.isfinite(r[k]) and r[k] > 0.0, (r, k)
        assert r['gain'] == pytest.approx(r['late_rms_off'] / r['late_rms'], rel=1e-12)
        assert r['meets_target'] == study.meets_target(r['late_rms'], r['late_rms_off'],
                                                       r['violations'])
        assert r['late_rms_ctc'] < r['late_rms']     # the true model is the floor
    table = (out / 'table.md').read_text()
    assert '## learning' in table and 'learning off [m]' in table and 'ctc [m]' in table
    assert sum(line.startswith(('| iblf | ', '| nn | ')) and '-' in line.split('|')[2]
               for line in table.splitlines()) == len(rows)
    assert json.loads((out / 'summary.json').read_text())['learning']['rows'] == rows


@pytest.mark.slow
def test_a_learning_cell_is_the_reference_run_on_its_own(learned):
    """The batch runs one robot per reference: each cell equals that reference alone, with
    learning off and under computed torque, in the table's conditions (limits 1000, start on
    the reference, no noise)."""
    _, res, _ = learned
    refs = [r for _, r in study.run_references(SPEC)]
    sc = study.learning_scenario(SPEC)
    assert sc.plant['noise_position_std'] == 0.0
    assert sc.controller['effort_limit'] == [study.LEARNING_LIMIT] * 3
    off = references.run_references(references.learning_off(sc), [refs[2]], law='nn')
    ctc = references.run_references(sc, [refs[1]], law='ctc')
    cols = res['learning']['columns']
    assert off['late_rms'][0] == pytest.approx(cols['nn-off']['late_rms'][2], rel=1e-9)
    assert ctc['late_rms'][0] == pytest.approx(cols['ctc']['late_rms'][1], rel=1e-9)


@pytest.mark.slow
def test_the_learning_table_is_reproducible_from_the_seed_and_cached(tmp_path, learned):
    out, res, _ = learned
    again = run_learning(SPEC, ['iblf'], tmp_path)
    assert again['computed'] == 3                                 # iblf, iblf-off, ctc
    for k in ('iblf', 'iblf-off', 'ctc'):
        assert np.array_equal(again['columns'][k]['late_rms'],
                              res['learning']['columns'][k]['late_rms']), k
    assert run_learning(SPEC, LAWS, out)['computed'] == 0          # all cached: none rerun


def test_cli_suite_refusals_name_the_problem(tmp_path):
    def run(*args):
        return subprocess.run([sys.executable, '-m', 'ibnlf_ros.offline.study', *args,
                               '--out', str(tmp_path / 'o')], capture_output=True, text=True,
                              timeout=120)
    r = run('tuned', '--reference', 'suite', '--compiled', '--runs', '1')
    assert r.returncode == 2 and '--reference suite' in r.stderr and 'numpy' in r.stderr
    r = run('tuned', '--reference', 'suite', '--learning', '-1', '--runs', '1')
    assert r.returncode == 2 and 'learning must be an integer >= 0' in r.stderr
    with pytest.raises(ValueError, match='learning must be'):
        StudySpec('tuned', runs=1, reference='suite', learning=1.5)
