"""The compiled hot path's reference schedule (hotpath_rt.c: trajectories handed over as
flat piecewise polynomials, sampled in C) against ``ReferenceManager.sample``, to 1e-12:
linear, cubic and quintic trajectories and single points, sampled before, inside, at the
knots of and after each, across switches: "now" trajectories before the first sample,
future starts, and a trajectory that replaces the ones scheduled after its start."""

import ctypes

import numpy as np
import pytest

from ibnlf_ros.core.reference import PointTrajectory, ReferenceManager

rt = pytest.importorskip('ibnlf_ros.nodes.rt')


@pytest.fixture(scope='module')
def lib():
    try:
        return rt.library()
    except rt.HotPathUnavailable as exc:     # no rcl headers: the python path only
        pytest.skip(str(exc))


def random_traj(rng, degree, n):
    t = np.cumsum(rng.uniform(0.05, 0.4, n)) - 0.05
    x = rng.uniform(-0.5, 0.5, (n, 3))
    v = rng.normal(0.0, 0.3, (n, 3)) if degree >= 3 else None
    a = rng.normal(0.0, 1.0, (n, 3)) if degree == 5 else None
    return PointTrajectory(t, x, v, a)


class Both:
    def __init__(self, lib):
        self.lib, self.h = lib, lib.ibnlf_rt_offline()
        self.ref = ReferenceManager()
        self.keep = []
        self.next_id = 1

    def add(self, start, traj):
        self.ref.add(start, traj)
        r, arrays = rt.trajectory_record(traj, start, self.next_id)
        self.next_id += 1
        self.keep.append((r, arrays))
        assert self.lib.ibnlf_rt_add_reference(self.h, ctypes.byref(r)) == 0

    def sample(self, t_ns):
        out = np.zeros(9)
        rc = self.lib.ibnlf_rt_sample_reference(self.h, int(t_ns), out.ctypes.data)
        assert rc == 0
        want = np.concatenate(self.ref.sample(int(t_ns)))
        err = np.max(np.abs(out - want) / np.maximum(1.0, np.abs(want)))
        assert err <= 1e-12, f'at t = {t_ns} ns: C {out.tolist()} vs numpy {want.tolist()}'

    def close(self):
        self.lib.ibnlf_rt_offline_free(self.h)


@pytest.mark.parametrize('degree', [1, 3, 5])
def test_one_trajectory_everywhere(lib, degree):
    rng = np.random.default_rng(degree)
    b = Both(lib)
    tr = random_traj(rng, degree, 12)
    b.add(None, tr)
    t0 = 5_000_000_000
    times = np.concatenate([rng.uniform(-0.2, tr.end_time + 0.3, 400),
                            tr.t, [tr.end_time, tr.end_time + 1e-9]])
    for t in np.sort(times):
        b.sample(t0 + max(int(round(t * 1e9)), 0))
    b.close()


def test_switches_early_future_replacing_and_single_points(lib):
    rng = np.random.default_rng(7)
    b = Both(lib)
    # two "now" trajectories before any sample: both start at the first sample, the
    # second replaces the first
    b.add(None, random_traj(rng, 5, 6))
    b.add(None, random_traj(rng, 3, 4))
    t = 1_000_000_000
    b.sample(t)
    for k in range(200):
        t += 1_000_000
        if k == 20:
            b.add(t + 50_000_000, random_traj(rng, 1, 5))          # from 50 ms on
        if k == 40:
            b.add(t + 30_000_000, random_traj(rng, 5, 8))          # and another after it
        if k == 45:
            b.add(t + 10_000_000, PointTrajectory([0.0], [[0.1, 0.2, 0.3]]))  # replaces both
        if k == 100:
            b.add(None, random_traj(rng, 3, 3))                   # now: the last sample's t
        if k == 150:
            b.add(t - 5_000_000, random_traj(rng, 5, 4))          # started 5 ms ago
        b.sample(t)
    b.close()
