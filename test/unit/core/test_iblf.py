"""iBLF math against independent references: mpmath at 50 digits, quadrature of (6), and a
central finite difference of alpha along a trajectory."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ibnlf_ros.core import iblf

# mpmath has no rosdep key of its own (python3-sympy brings it; pip install mpmath)
mp = pytest.importorskip('mpmath', reason='mpmath not installed: pip install mpmath')

mp.mp.dps = 50
KC = 0.25


def _ref(x, xd, kc):
    """A, rho_bar, d rho_bar/dx, d rho_bar/dxd, V from integral representations in mpmath.

    A = int_0^1 f'(xd + t z) dt; dA/dx = int t f''(.) dt; dA/dxd = int (1 - t) f''(.) dt;
    V = int_0^z s kc^2 / (kc^2 - (s + xd)^2) ds, equation (6).
    """
    x, xd, kc = mp.mpf(x), mp.mpf(xd), mp.mpf(kc)
    z = x - xd
    fp = lambda u: kc / (kc ** 2 - u ** 2)                          # noqa: E731
    fpp = lambda u: 2 * kc * u / (kc ** 2 - u ** 2) ** 2            # noqa: E731
    A = mp.quad(lambda t: fp(xd + t * z), [0, 1])
    dAx = mp.quad(lambda t: t * fpp(xd + t * z), [0, 1])
    dAd = mp.quad(lambda t: (1 - t) * fpp(xd + t * z), [0, 1])
    ex = kc ** 2 - x ** 2
    rb = ex * A / kc
    drx = (-2 * x * A + ex * dAx) / kc
    drd = ex * dAd / kc
    V = mp.quad(lambda s: s * kc ** 2 / (kc ** 2 - (s + xd) ** 2), [0, z])
    return [float(v) for v in (A, rb, drx, drd, V)]


def _cases():
    out = []
    for xd in (0.0, 0.1, -0.2, 0.2, 0.2499, -0.2499):
        for z in (0.0, 1e-14, -1e-12, 1e-9, -1e-7, 1e-5, -1e-3, 0.01, -0.05, 0.1, -0.3):
            if abs(xd + z) < KC:
                out.append((xd + z, xd))
    for xd in (0.0, 0.1, -0.2, 0.24):
        for s in (1, -1):
            out += [(s * (KC - 1e-9), xd), (s * (KC - 1e-6), xd), (xd, s * (KC - 1e-9))]
    return out


def _rel(got, ref, scale):
    return abs(got - ref) / max(abs(ref), scale)


@pytest.mark.parametrize('x,xd', _cases())
def test_against_mpmath_from_zero_error_to_the_barrier(x, xd):
    A, rb, drx, drd, V = _ref(x, xd, KC)
    got_rb, got_drx, got_drd = iblf.rho_bar_partials(x, xd, KC)
    # derivatives may cross zero: their scale is the size of the terms that make them
    dscale = 1e-3 * (abs(A) + abs(drx) + abs(drd))
    assert _rel(iblf.divided_difference(x, xd, KC), A, 0.0) < 1e-10
    assert _rel(got_rb, rb, 0.0) < 1e-10
    assert _rel(got_drx, drx, dscale) < 1e-10
    assert _rel(got_drd, drd, dscale) < 1e-10
    if x != xd:
        assert _rel(iblf.iblf_value(x, xd, KC), V, 0.0) < 1e-10
    else:
        assert iblf.iblf_value(x, xd, KC) == 0.0


def test_limits_of_rho_at_zero_error_match_12():
    xd = np.array([-0.2, 0.0, 0.1])
    assert np.allclose(iblf.rho(xd, xd, KC), KC ** 2 / (KC ** 2 - xd ** 2), rtol=1e-15)


def test_f_is_atanh_and_odd_near_the_barrier():
    u = np.array([-(KC - 1e-12), -0.1, 0.0, 1e-8, KC - 1e-12])
    ref = [float(mp.atanh(mp.mpf(v) / KC)) for v in u]
    assert np.allclose(iblf.f(u, KC), ref, rtol=1e-12, atol=0)


def test_phi_and_alpha_follow_13_and_18():
    x, xd, dxd = 0.1, 0.05, 0.3
    rho = float((mp.atanh(mp.mpf(x) / KC) - mp.atanh(mp.mpf(xd) / KC)) / (x - xd)) * KC
    alpha = -5.0 * (x - xd) + (KC ** 2 - x ** 2) * dxd * rho / KC ** 2
    assert iblf.virtual_control(x, xd, dxd, KC, 5.0) == pytest.approx(alpha, rel=1e-13)
    assert iblf.barrier_term(x, xd, KC) == pytest.approx(KC ** 2 * (x - xd) / (KC ** 2 - x ** 2))


def test_alpha_dot_matches_central_difference_along_a_trajectory():
    """d/dt alpha(x(t), dx_d(t) ...) by central differences vs the analytic alpha_dot."""
    kc = np.array([0.25, 1.3, 1.3])
    kz = 5.0
    t = np.linspace(0.0, 2.0, 41)

    def traj(t):
        x = np.stack([0.2 + 0.03 * np.sin(3 * t), 0.9 * np.cos(2 * t), 0.8 * np.sin(2.5 * t)], -1)
        dx = np.stack([0.09 * np.cos(3 * t), -1.8 * np.sin(2 * t), 2.0 * np.cos(2.5 * t)], -1)
        # reference passes through x at some times (z = 0 exactly) and away at others
        xd = np.stack([0.2 + 0.03 * np.sin(3 * t) * np.cos(t), 0.9 * np.cos(2 * t - 0.05),
                       0.8 * np.sin(2.5 * t)], -1)
        return x, dx, xd

    def xd_derivs(t, h=1e-4):
        p = lambda s: traj(s)[2]  # noqa: E731
        return (p(t + h) - p(t - h)) / (2 * h), (p(t + h) - 2 * p(t) + p(t - h)) / h ** 2

    h = 1e-5
    for ti in t:
        x, dx, xd = traj(ti)
        dxd, ddxd = xd_derivs(ti)
        _, dalpha = iblf.virtual_control_rate(x, dx, xd, dxd, ddxd, kc, kz)
        ap = iblf.virtual_control(*[traj(ti + h)[i] for i in (0, 2)], xd_derivs(ti + h)[0], kc, kz)
        am = iblf.virtual_control(*[traj(ti - h)[i] for i in (0, 2)], xd_derivs(ti - h)[0], kc, kz)
        fd = (ap - am) / (2 * h)
        assert np.allclose(dalpha, fd, rtol=1e-4, atol=1e-4), (ti, dalpha, fd)


@settings(max_examples=200, deadline=None)
@given(a=st.floats(-0.999, 0.999), b=st.floats(-0.999, 0.999))
def test_partials_finite_and_consistent_with_finite_differences(a, b):
    """Property: everywhere inside the box the partials are finite and match differences."""
    x, xd = a * KC, b * KC
    rb, drx, drd = iblf.rho_bar_partials(x, xd, KC)
    assert np.isfinite([rb, drx, drd]).all()
    h = 1e-7 * KC
    if abs(x) + h < KC and abs(xd) + h < KC:
        fdx = (iblf.rho_bar(x + h, xd, KC) - iblf.rho_bar(x - h, xd, KC)) / (2 * h)
        fdd = (iblf.rho_bar(x, xd + h, KC) - iblf.rho_bar(x, xd - h, KC)) / (2 * h)
        scale = 1.0 + abs(drx) + abs(drd)
        assert abs(fdx - drx) < 1e-4 * scale
        assert abs(fdd - drd) < 1e-4 * scale


def test_the_one_axis_float_path_is_axis_terms_to_the_last_bit():
    """axis_terms_one (the node's step, an ``if`` per branch) against axis_terms on floats
    (ops=SCALAR, every ``where`` evaluating both branches): the same bits, on the cases above
    (z = 0, tiny z, the series of T, the direct T, the far branch of atanh near the barrier)
    and on random states with random gains; each branch of w is taken."""
    rng = np.random.default_rng(7)
    rows = [(x, xd, KC) for x, xd in _cases()]
    for kc in (0.25, 1.3, 0.07):
        a, b = rng.uniform(-0.9999, 0.9999, (2, 300))
        rows += [(u * kc, v * kc, kc) for u, v in zip(a.tolist(), b.tolist())]
    ws = []
    for x, xd, kc in rows:
        dx, dxd, ddxd, kz = rng.normal(size=3).tolist() + [float(rng.uniform(0.1, 50.0))]
        want = iblf.axis_terms(x, dx, xd, dxd, ddxd, kc, kz, ops=iblf.SCALAR)
        got = iblf.axis_terms_one(x, dx, xd, dxd, ddxd, kc, kz)
        assert got == tuple(want), (x, xd, kc, got, want)        # exact: the same operations
        ws.append(abs(iblf._pieces(x, xd, kc, iblf.SCALAR)[0]))
    ws = np.array(ws)
    assert (ws == 0.0).any() and ((ws > 0.0) & (ws < iblf._SERIES)).any()
    assert ((ws >= iblf._SERIES) & (ws <= iblf._W_BRANCH)).any() and (ws > iblf._W_BRANCH).any()
