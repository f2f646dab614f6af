"""A closed loop on a URDF arm, offline: the 7-joint Panda of the `panda` scenario."""

import numpy as np
import pytest


@pytest.mark.slow
def test_panda_scenario_learns_inside_the_box():
    """`simulate panda` (20 s): no violation, and the NN learns (the error of the last 4 s
    far below that of the first 4 s)."""
    from ibnlf_ros.offline.simulate import metrics_of, simulate
    from ibnlf_ros.scenario import load_scenario
    sc = load_scenario('panda')
    run = simulate(sc)
    m = metrics_of(sc, run)
    assert m['violations'] == 0 and run['tau'].shape[1] == 7
    assert np.all(np.abs(run['tau']) <= np.array([87.0] * 4 + [12.0] * 3))
    z = run['z']
    early = np.sqrt(np.mean(np.sum(z[run['t'] < 4.0] ** 2, axis=1)))
    assert m['rms_z_total'] < early / 20.0
    assert max(m['max_abs_x_over_kc']) > 0.85          # it comes close to the +y face
