"""The benchmark command still runs and prints its JSON (no timing is asserted,
docs/performance.md)."""

import json
import subprocess
import sys

import pytest
from repo import ROOT


@pytest.mark.slow
def test_benchmark_command_prints_figures_with_their_baselines():
    r = subprocess.run([sys.executable, str(ROOT / 'benchmarks' / 'bench.py'), '--quick',
                        '--only', 'core', 'offline', 'general'], capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    core = doc['core_step']
    assert {'median_us', 'p99_us', 'min_us', 'max_us'} <= set(core['step'])
    assert core['bare_rbf_eval']['median_us'] > 0 and core['ratio_step_to_rbf'] > 0
    off = doc['offline']
    assert off['montecarlo_runs'] == 64 and off['ratio_batched_to_serial'] > 0
    gen = doc['general']                   # the node step with general, C against numpy
    assert {'median_us', 'p99_us'} <= set(gen['node_step']['general'])
    assert gen['node_step']['ratio_general_to_tuned'] > 0
    assert gen['node_step']['general_features'] == 11       # general's regressor, one theta
    for case in ('one_robot', 'batch'):
        assert gen['engines'][case]['ratio_c_to_numpy'] > 0
    assert 'bench: core step' in r.stderr                        # progress
