"""The compiled engine (sim_plant.fast) against the numpy reference, to 1e-9.

The first test in a clean checkout compiles the kernels (about 20 s on the 2-core CI machine;
numba caches them on disk next to sim_plant/fast_numba.py, so later runs load them in ~0.3 s).
"""

import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip('numba', reason='the compiled engine needs numba: pip install numba')

from engine_check import agree  # noqa: E402

from sim_plant.fast import simulate_batch_fast  # noqa: E402
from sim_plant.montecarlo import sample_initial_states  # noqa: E402
from sim_plant.safety import _disturbance, draw_feasible, with_limits  # noqa: E402
from sim_plant.simulate import simulate, simulate_batch  # noqa: E402


def test_paper_one_robot_matches_the_numpy_path(paper):
    sc = paper.with_duration(0.3)
    a, b = simulate(sc), simulate(sc, engine='numba')
    agree(a, b)
    assert np.array_equal(a['t'], b['t'])


def test_tuned_batch_from_random_starts_matches_the_numpy_path(tuned):
    sc = tuned.with_duration(0.3)
    q0, payload, _ = sample_initial_states(sc, 3, seed=4)
    args = (sc, q0, np.zeros_like(q0), payload)
    agree(simulate_batch(*args), simulate_batch_fast(*args))


def test_under_limits_noise_and_disturbances_with_the_safety_filter_acting(tuned):
    """The study's setting: effort limits of 30, noise, step disturbances; the brake, the
    allocation and the push-back all act (checked on the reference run)."""
    sc = with_limits(tuned, 30.0, (1e-4, 1e-3), 0.6, seed=2)
    draws = draw_feasible(sc.with_duration(1.0), 4, seed=2)
    d = 3.0 * draws['d']                                   # beyond the promise, on purpose
    args = (sc, draws['q0'], np.zeros_like(draws['q0']), draws['payload'])
    a = simulate_batch(*args, disturbance=_disturbance(d, draws['t_on'], draws['t_off']),
                       track=1)
    b = simulate_batch_fast(*args, step_disturbance=(d, draws['t_on'], draws['t_off']),
                            track=1)
    assert np.count_nonzero(a['saturated']) > 50 and np.max(a['shortfall']) > 0.0
    agree(a, b)


def test_what_it_does_not_support_is_refused_by_name(paper):
    with pytest.raises(NotImplementedError, match="law iblf only, got 'pd'"):
        simulate_batch_fast(paper, law='pd')
    with pytest.raises(NotImplementedError, match='no lost states or delays'):
        simulate_batch_fast(paper, drop_every=3)
    with pytest.raises(NotImplementedError, match='not a callable'):
        simulate_batch_fast(paper, disturbance=lambda t: np.zeros((1, 3)))


def test_simulate_cli_numba_engine_without_figure(tmp_path):
    r = subprocess.run([sys.executable, '-m', 'sim_plant.simulate', 'paper', '--duration',
                        '0.2', '--engine', 'numba', '--no-figure', '--out', str(tmp_path)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / 'metrics.json').is_file() and not (tmp_path / 'figure.png').exists()
