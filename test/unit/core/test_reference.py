"""Exact bounds of a reference: per-axis max |x_d| from the extrema of every polynomial
segment, checked against independent references (dense sampling, 50-digit mpmath)."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ibnlf_ros.core.errors import ReferenceError_
from ibnlf_ros.core.reference import (
    PointTrajectory,
    ReferenceManager,
    Sinusoid,
    Waypoints,
    check_inside,
    polynomial_peaks,
    shifted,
)

# mpmath has no rosdep key of its own (python3-sympy brings it; pip install mpmath)
mpmath = pytest.importorskip('mpmath', reason='mpmath not installed: pip install mpmath')
mpmath.mp.dps = 50


def _trajectory(rng, n, degree, scale=1.0):
    t = np.cumsum(rng.uniform(0.01, 1.0, n))
    x, v, a = (rng.uniform(-1, 1, (n, 3)) * scale for _ in range(3))
    return PointTrajectory(t, x, v if degree > 1 else None, a if degree > 3 else None)


def _dense_peak(traj, per_segment=2 ** 16):
    """max |x_d| by sampling every segment on a fine grid that includes its end points."""
    u = np.linspace(0.0, 1.0, per_segment + 1)
    peak = np.abs(traj.x).max(axis=0)
    for k in range(traj.t.size - 1):
        ts = traj.t[k] + (traj.t[k + 1] - traj.t[k]) * u
        peak = np.maximum(peak, np.abs(traj.sample(ts)[0]).max(axis=0))
    return peak


def _hermite_mp(p0, v0, a0, p1, v1, a1, h, degree):
    """Power-basis coefficients in s = (t - t_k) / h of the Hermite segment, solved from its
    end conditions in 50 digits (independent of the code's basis matrices)."""
    conds = [(0, 0, p0), (1, 0, p1)]
    if degree >= 3:
        conds += [(0, 1, v0 * h), (1, 1, v1 * h)]
    if degree == 5:
        conds += [(0, 2, a0 * h * h), (1, 2, a1 * h * h)]
    n = degree + 1
    rows, rhs = [], []
    for s, der, val in conds:
        rows.append([mpmath.mpf(0) if j < der else
                     mpmath.mpf(math.factorial(j) // math.factorial(j - der)) *
                     mpmath.mpf(s) ** (j - der) for j in range(n)])
        rhs.append(mpmath.mpf(val))
    return list(mpmath.lu_solve(mpmath.matrix(rows), mpmath.matrix(rhs)))


def _peak_mp(coef, grid=4096):
    """max |p(s)| on [0, 1] in 50 digits: the end points and every sign change of p',
    located on a float grid and bisected in 50 digits (multiple roots included)."""
    d = [j * coef[j] for j in range(1, len(coef))]
    u = np.linspace(0.0, 1.0, grid + 1)
    dp = np.polynomial.polynomial.polyval(u, [float(v) for v in d])
    cands = [mpmath.mpf(0), mpmath.mpf(1)] + [mpmath.mpf(float(u[i]))
                                              for i in np.flatnonzero(dp == 0.0)]
    for i in np.flatnonzero(dp[:-1] * dp[1:] < 0.0):
        lo, hi = mpmath.mpf(float(u[i])), mpmath.mpf(float(u[i + 1]))
        slo = mpmath.sign(mpmath.polyval(d, lo, asc=True))
        for _ in range(80):
            mid = (lo + hi) / 2
            if mpmath.sign(mpmath.polyval(d, mid, asc=True)) == slo:
                lo = mid
            else:
                hi = mid
        cands.append(lo)
    return max(abs(mpmath.polyval(coef, s, asc=True)) for s in cands)


@pytest.mark.parametrize('degree', [1, 3, 5])
def test_dense_sampling_never_exceeds_the_exact_bound_and_comes_within_1e_9(degree):
    rng = np.random.default_rng(degree)
    for _ in range(20):
        traj = _trajectory(rng, int(rng.integers(2, 6)), degree)
        bound, dense = traj.bounds(), _dense_peak(traj)
        assert np.all(dense <= bound), (dense, bound)
        assert np.all(bound - dense < 1e-9), (dense, bound)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2 ** 32 - 1), degree=st.sampled_from([3, 5]),
       n=st.integers(2, 5), scale=st.sampled_from([1e-3, 1.0, 30.0]))
def test_bound_matches_50_digit_extrema_of_random_segments(seed, degree, n, scale):
    rng = np.random.default_rng(seed)
    traj = _trajectory(rng, n, degree, scale)
    want = np.zeros(3)
    for k in range(n - 1):
        h = traj.t[k + 1] - traj.t[k]
        for i in range(3):
            coef = _hermite_mp(traj.x[k, i], traj.v[k, i], traj.a[k, i], traj.x[k + 1, i],
                               traj.v[k + 1, i], traj.a[k + 1, i], h, degree)
            want[i] = max(want[i], float(_peak_mp(coef)))
    got = traj.bounds()
    assert np.all(got >= want * (1 - 1e-13)), (got, want)
    assert np.all(got - want <= 1e-12 * np.maximum(want, 1.0)), (got, want)


@settings(max_examples=100, deadline=None)
@given(coef=st.lists(st.lists(st.floats(-10, 10), min_size=6, max_size=6), min_size=1,
                     max_size=8))
def test_polynomial_peaks_match_50_digit_extrema(coef):
    c = np.array(coef).T                                # (6, M): powers first
    got = polynomial_peaks(c)
    for m in range(c.shape[1]):
        want = float(_peak_mp([mpmath.mpf(float(v)) for v in c[:, m]]))
        assert want <= got[m] <= want + 1e-12 * max(want, 1.0), (c[:, m], got[m], want)


@pytest.mark.parametrize('coef,want', [
    ([0.5, 0, 0, 0, 0, 0], 0.5),                        # constant
    ([-0.2, 1.0, 0, 0, 0, 0], 0.8),                     # linear: the end point
    ([0, 1.0, -1.0, 0, 0, 0], 0.25),                    # quadratic inside a quintic
    ([0, 0, 0, 1.0, 0, 0], 1.0),                        # p' = 3 s^2: double root at 0
    ([0.125, -0.75, 1.5, -1.0, 0, 0], 0.125),           # (0.5 - s)^3: inflection, ends win
    ([0, 0, 0, 0, 0, 1e-300], 1e-300),                  # tiny but non-zero
    ([0, 16.0, -48.0, 32.0, 0, 0], 16 / 6 / 3 ** 0.5),  # 16 s (1 - s)(1 - 2 s)... cubic
])
def test_polynomial_peaks_of_degenerate_segments(coef, want):
    c = np.array(coef, dtype=float)[:, None]
    s = np.linspace(0.0, 1.0, 2 ** 20 + 1)
    dense = np.max(np.abs(np.polynomial.polynomial.polyval(s, c[:, 0])))
    got = polynomial_peaks(c)[0]
    assert dense <= got and got - dense < 1e-10 and got == pytest.approx(want, rel=1e-9)


def _issue_case():
    """Quintic points well inside |x_1| < 0.25 whose curve between them rises above the
    box, by so little that 32 samples per segment stay inside."""
    t = [0.0, 1.0, 2.0]
    x = [[0.0, 0.0, 0.0], [0.2, 0.0, 0.0], [0.0, 0.0, 0.0]]
    v = [[0.0, 0.0, 0.0], [0.3, 0.0, 0.0], [0.0, 0.0, 0.0]]
    a = [[0.0, 0.0, 0.0], [-4.0, 0.0, 0.0], [0.0, 0.0, 0.0]]
    return PointTrajectory(t, x, v, a)


def test_reference_leaving_the_box_between_points_is_refused():
    traj = _issue_case()
    coarse = np.abs(traj.sample(np.linspace(0.0, 2.0, 2 * 32 + 1))[0]).max(axis=0)
    true_peak = _dense_peak(traj)[0]
    kc = [0.5 * (coarse[0] + true_peak), 1.0, 1.0]        # between the samples and the curve
    assert np.all(np.abs(traj.x) < kc) and np.all(coarse < kc) and true_peak > kc[0]
    with pytest.raises(ReferenceError_, match=r'reference leaves the constraint set on axis '
                                              r'\[1\]: max \|x_d\| = \[0\.2'):
        check_inside(traj, kc)
    check_inside(traj, [true_peak + 1e-9, 1.0, 1.0])     # just above the curve: accepted


def test_a_single_point_is_bounded_by_itself_and_after_the_end_nothing_grows():
    one = PointTrajectory([0.5], [[0.1, -0.2, 0.3]])
    assert one.bounds().tolist() == [0.1, 0.2, 0.3]
    traj = _issue_case()
    x_after = traj.sample(np.array([-1.0, 5.0, 100.0]))[0]
    assert np.all(np.abs(x_after) <= traj.bounds())


def test_bound_is_computed_once_and_cannot_be_changed_by_a_caller():
    traj = _issue_case()
    b = traj.bounds()
    assert traj.bounds() is b and traj.bounds(0.0, 1.0) is b
    with pytest.raises(ValueError, match='read-only'):
        b[0] = 0.0


def test_rest_to_rest_waypoints_peak_at_their_points():
    w = Waypoints([0.0, 1.0, 3.0], [[0.1, 0.2, -0.3], [0.15, -0.5, 0.1], [0.0, 0.0, 0.0]])
    gap = w.bounds() - np.abs(w.x).max(axis=0)        # monotone segments: only rounding room
    assert np.all(gap >= 0.0) and np.all(gap < 1e-12)


def test_sinusoid_bound_is_exact():
    s = Sinusoid(offset=np.array([0.2, 0.0, -0.1]), sin_amp=np.array([0.0, 0.3, 0.4]),
                 cos_amp=np.array([0.0, -0.4, 0.3]), omega=np.array([1.0, 2.0, 3.0]))
    x = s.sample(np.linspace(0.0, 2 * np.pi, 200001))[0]
    dense = np.abs(x).max(axis=0)
    assert np.all(dense <= s.bounds(0, 1) + 1e-15) and np.all(s.bounds(0, 1) - dense < 1e-9)


def test_manager_bounds_cover_every_stored_trajectory():
    m = ReferenceManager()
    assert m.bounds().tolist() == [0.0, 0.0, 0.0]
    a = PointTrajectory([0.0, 1.0], [[0.1, 0.0, 0.0], [0.0, 0.3, 0.0]])
    b = _issue_case()
    m.add(None, a)
    m.add(None, b)
    assert np.array_equal(m.bounds(), np.maximum(a.bounds(), b.bounds()))


def test_a_trajectory_whose_polynomials_overflow_is_refused():
    with pytest.raises(ReferenceError_, match=r'segment 1 \(points 1 and 2\) overflows'):
        PointTrajectory([0.0, 1.0, 1e300], [[0.0, 0.0, 0.0], [0.1, 0.1, 0.1], [0.0] * 3],
                        [[0.0] * 3, [1e300, 0.0, 0.0], [0.0] * 3])


def test_check_inside_counts_a_nan_bound_as_outside():
    class Broken:
        def bounds(self, t0, t1):
            return np.array([math.nan, 0.0, 0.0])
    with pytest.raises(ReferenceError_, match=r'on axis \[1\]: max \|x_d\| = \[nan'):
        check_inside(Broken(), [1.0, 1.0, 1.0])


def test_a_trajectory_in_force_holds_its_points_and_no_coefficient_table():
    """A 100,000-point quintic held by the controller costs its points (t, x, v, a) and the
    segment durations, 11 doubles a point (8.8 MB), not a coefficient table besides
    (18 more doubles a point: the controller's RSS grew by 38-42 MB per such reference
    with it, against issue 19's 30 MB); sampling builds a segment's polynomial from its
    points and agrees with the whole-table evaluation."""
    rng = np.random.default_rng(7)
    n = 100_000
    tr = _trajectory(rng, n, 5)
    held = sum(v.nbytes for v in vars(tr).values() if isinstance(v, np.ndarray))
    limit = 11 * 8 * n + 3 * 8                       # and the peak, 3 doubles
    assert held <= limit, f'{held / 1e6:.1f} MB held, expected at most {limit / 1e6}'
    ts = rng.uniform(tr.t[0], tr.t[-1], 200)
    coef = tr._coef                                  # the table, built for this check only
    for t in ts:
        k = int(np.searchsorted(tr.t, t, side='right') - 1)
        s = (t - tr.t[k]) / tr._h[k]
        want = sum(coef[k, j] * s ** j for j in range(6))
        x, _, _ = tr.sample(float(t))
        assert np.allclose(x, want, rtol=1e-12, atol=1e-12)


def test_the_intake_builds_the_coefficient_table_once(monkeypatch):
    """Construction, its overflow check, the exact peak and the box check together build the
    whole-trajectory table once: each build of a 100,000-point quintic's table holds the GIL
    for 50-100 ms on the python 1 kHz path (a second one, for the peak, doubled the stall)."""
    from ibnlf_ros.core import reference as R
    builds = []
    real = R.PointTrajectory._segment_coef

    def counting(self, k):
        if np.ndim(k):
            builds.append(np.size(k))
        return real(self, k)

    monkeypatch.setattr(R.PointTrajectory, '_segment_coef', counting)
    tr = _trajectory(np.random.default_rng(3), 2_000, 5)
    R.check_inside(tr, np.full(3, 1e9))
    assert tr.peak is tr.peak and builds == [1_999]
    # a centred box: one more build, once (the controller's own box check, then its sample)
    R.check_inside(tr, np.full(3, 1e9), center=[0.01, 0.0, -0.2])
    tr.peak_about([0.01, 0.0, -0.2])
    assert builds == [1_999, 1_999]


@pytest.mark.parametrize('n', [1, 2, 3, 40])
@pytest.mark.parametrize('degree', [1, 3, 5])
def test_the_peak_about_a_centre_is_the_peak_of_the_shifted_points(n, degree):
    """peak_about(c) shifts the table's constant terms; the reference is a trajectory built
    from the shifted points (``shifted``), and both bound a dense sampling from above."""
    rng = np.random.default_rng(n * 10 + degree)
    tr = _trajectory(rng, n, degree)
    for c in ([0.3, -0.2, 0.05], [5.0, 0.0, -5.0]):
        got = tr.peak_about(c)
        want = shifted(tr, c).peak
        np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-15)
        ts = np.linspace(tr.t[0] - 1, tr.t[-1] + 1, 20_001)
        dense = np.abs(tr.sample(ts)[0] - np.asarray(c)).max(axis=0)
        assert np.all(dense <= got * (1 + 1e-12) + 1e-15)


@pytest.mark.parametrize('degree', [1, 3, 5])
def test_a_held_point_samples_exactly_at_every_time(degree):
    """A reference that holds a setpoint (every point the same, zero velocity and
    acceleration) samples exactly that point, with velocity and acceleration exactly 0, at
    every time and by both the scalar and the array path: a held arm's command must not
    jitter in its last bits (a review's bit-exact check saw 2,000 distinct samples of one
    held point when the Hermite weights were summed before the data)."""
    t = np.arange(3001) * 0.01
    x = np.tile([0.2, 0.6, 0.8], (3001, 1))
    v = None if degree == 1 else 0 * x
    a = None if degree < 5 else 0 * x
    tr = PointTrajectory(t, x, v, a)
    ts = np.linspace(0.0013, 29.99, 500)
    for got in [tr.sample(float(s)) for s in ts] + [tr.sample(ts)]:
        xs, dx, ddx = (np.reshape(g, (-1, 3)) for g in got)
        assert np.array_equal(xs, np.broadcast_to(x[0], xs.shape)), xs[xs != x[0]][:3]
        assert not dx.any() and not ddx.any()
