"""Barrier-first allocation under effort limits (issue 11, docs/history.md): the pure pieces and
the law."""

from fractions import Fraction

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from ibnlf_ros.core import saturation
from ibnlf_ros.core.controller import IblfController
from ibnlf_ros.core.errors import ParameterError
from ibnlf_ros.core.kinematics import RRPKinematics
from ibnlf_ros.params.controller import controller_params_from

KIN = RRPKinematics()
LIM = np.array([100.0, 80.0, 60.0])
vec = arrays(np.float64, (4, 3), elements=st.floats(-400.0, 400.0))


def _largest_sigmas_exactly(ts, tt, lim):
    """Independent reference, in exact rational arithmetic on the given floats: for each
    joint the largest sigma in [0, 1] with |ts + sigma tt| <= lim (ts within its limit)."""
    out = []
    for a, b, m in zip(ts.tolist(), tt.tolist(), lim.tolist()):
        a, b, m = Fraction(a), Fraction(b), Fraction(m)
        s = Fraction(1) if b == 0 else ((m if b > 0 else -m) - a) / b
        out.append(min(max(s, Fraction(0)), Fraction(1)))
    return out


def _sigma_matches(sigma, ts, tt, lim):
    """sigma against the exact reference (the smallest of the joints' largest sigmas),
    compared as effort on the joint that binds, to float rounding relative to the magnitudes
    there. (As effort on the largest tracking term instead, a binding joint with a tiny
    one makes a rounding-size slack a large sigma, and a large effort on another joint:
    99.99 + 0.02 sigma <= 100 beside 150 sigma gave 7.5e-7 against a 1e-12 bisection slack.)
    """
    if len(ts) == 0:
        return True
    refs = _largest_sigmas_exactly(ts, tt, lim)
    j = min(range(len(refs)), key=refs.__getitem__)
    tol = 1e-12 * (lim[j] + abs(ts[j]) + abs(tt[j]))
    return abs(float(Fraction(float(sigma)) - refs[j])) * abs(tt[j]) <= tol


@settings(max_examples=300, deadline=None)
@given(tau_s=vec, tau_t=vec)
@example(tau_s=np.full((4, 3), 100.0), tau_t=np.full((4, 3), 0.0625))   # found by hypothesis
@example(tau_s=np.array([[99.99, 0.0, 0.0]] * 4), tau_t=np.array([[0.02, 150.0, 0.0]] * 4))
@example(tau_s=np.array([[100.0, 0.0, 0.0]] * 4),               # at a limit, pushed out
         tau_t=np.array([[1.8e-277, 1.8e-277, 61.0]] * 4))
def test_allocation_never_exceeds_a_limit_and_keeps_the_barrier_part(tau_s, tau_t):
    tau, sigma, shortfall = saturation.allocate(tau_s, tau_t, LIM)
    assert np.all(np.abs(tau) <= LIM), (tau, LIM)
    assert np.all((0.0 <= sigma) & (sigma <= 1.0))
    assert np.allclose(shortfall, np.maximum(np.abs(tau_s) - LIM, 0.0), rtol=0, atol=0)
    for i in range(len(tau)):
        if np.all(np.abs(tau_s[i]) <= LIM):
            # feasible: the barrier component is realised exactly, tracking only shortened
            # along its own direction, by the largest factor the limits allow
            assert np.allclose(tau[i] - tau_s[i], sigma[i] * tau_t[i], rtol=1e-12, atol=1e-9)
            assert _sigma_matches(sigma[i], tau_s[i], tau_t[i], LIM), (tau_s[i], tau_t[i])
        else:
            # infeasible: a short joint gives the safety part its full limit, the others
            # keep the safety part exactly and tracking scaled by one common sigma
            short = shortfall[i] > 0
            assert np.all(np.sign(tau[i][short]) == np.sign(tau_s[i][short]))
            assert np.allclose(np.abs(tau[i][short]), LIM[short])
            rest = ~short
            assert np.allclose(tau[i][rest] - tau_s[i][rest], sigma[i] * tau_t[i][rest],
                               rtol=1e-12, atol=1e-9)
            assert _sigma_matches(sigma[i], tau_s[i][rest], tau_t[i][rest], LIM[rest])


def test_allocation_by_hand():
    # tracking would drive joint 3 over its limit: it is scaled by (60 - 40) / 40 = 0.5
    tau, sigma, sf = saturation.allocate(np.array([[10.0, 0.0, 40.0]]),
                                         np.array([[20.0, -30.0, 40.0]]), LIM)
    assert sigma[0] == pytest.approx(0.5)
    assert tau[0] == pytest.approx([20.0, -15.0, 60.0])
    assert np.all(sf == 0.0)
    # the barrier alone asks 90 N of a 60 N joint: 30 N short, that joint takes no tracking,
    # the others keep theirs
    tau, sigma, sf = saturation.allocate(np.array([[0.0, 0.0, 90.0]]),
                                         np.array([[5.0, 0.0, -1.0]]), LIM)
    assert sigma[0] == 1.0 and tau[0] == pytest.approx([5.0, 0.0, 60.0])
    assert sf[0] == pytest.approx([0.0, 0.0, 30.0])


def test_braking_speed_stops_a_double_integrator_exactly_at_the_wall():
    a, h = 8.0, np.array([0.0, 0.01, 0.3])
    v = saturation.braking_speed(h, a)
    assert np.allclose(v ** 2 / (2 * a), h)           # stopping distance v^2 / (2 a) = h
    assert saturation.braking_speed(np.array([-0.1]), a)[0] == 0.0


def test_brake_acts_only_on_a_fast_approach_or_in_the_wall_zone():
    kc = np.array([0.25, 1.3, 1.3])
    decel, gain, zone, k = saturation.brake_parameters(np.full(3, 100.0), 2.5, kc)
    assert decel == pytest.approx(0.2 * 100 / 2.5) and gain == pytest.approx(2.5 / 0.025)
    assert zone == pytest.approx(0.05 * kc) and k * zone == pytest.approx(np.full(3, 80.0 / 0.2))
    x = np.array([[0.0, 1.0, -1.0]])           # h = 0.3 on axes 2, 3: v_max = sqrt(4.8)
    vmax = np.sqrt(2 * decel * 0.3)
    slow = np.array([[5.0, 0.9 * vmax, -0.9 * vmax]])
    assert np.all(saturation.brake_force(x, slow, kc, decel, gain, zone, k) == 0.0)
    inward = np.array([[0.0, -5.0, 5.0]])
    assert np.all(saturation.brake_force(x, inward, kc, decel, gain, zone, k) == 0.0)
    fast = np.array([[0.0, vmax + 1.0, -(vmax + 1.0)]])
    f = saturation.brake_force(x, fast, kc, decel, gain, zone, k)
    assert f[0] == pytest.approx([0.0, -gain, gain])
    # at rest in the wall zone, half-way in: half the wall force, pointing back inside
    x = np.array([[0.25 - 0.5 * zone[0], 0.0, 0.0]])
    f = saturation.brake_force(x, np.zeros((1, 3)), kc, decel, gain, zone, k)
    assert f[0] == pytest.approx([-200.0, 0.0, 0.0])


@pytest.mark.parametrize('bad', [0.0, -1.0, float('nan'), float('inf')])
def test_a_bad_safety_mass_is_refused_naming_it(bad):
    with pytest.raises(ParameterError, match=r'safety_mass must be a finite number > 0'):
        saturation.brake_parameters(np.full(3, 100.0), bad, np.ones(3))


def test_push_back_gives_the_prismatic_joint_its_limit():
    # x3 beyond its bound: the old push scaled every joint by the most loaded one, so that
    # joint 3 got a few newtons against a disturbance of 90 N (issue 11, docs/history.md)
    q = KIN.ik(np.array([0.2, 0.3, 1.32]))
    J = KIN.jacobian(q)[None]
    x = KIN.fk(q)[None]
    kc = np.array([0.25, 1.3, 1.3])
    tau = saturation.push_back(J, x, kc, LIM)[0]
    share = (np.clip(x[0], -kc, kc) - x[0]) @ J[0]            # J^T p, p towards the box
    assert np.all(np.abs(tau) <= LIM)
    assert np.abs(tau[2]) == pytest.approx(LIM[2])
    assert np.sign(tau[2]) == np.sign(share[2])
    big = np.abs(share) >= 0.05 * np.max(np.abs(share))
    assert np.allclose(np.abs(tau[big]), LIM[big])


def _controller(limit):
    return IblfController(controller_params_from({'effort_limit': [limit] * 3}))


def test_within_the_limits_and_away_from_the_wall_the_law_is_the_papers_exactly():
    q = KIN.ik(np.array([0.21, 0.64, 0.84]))
    args = (q, np.array([0.1, -0.2, 0.05]), np.array([0.2, 0.6, 0.8]),
            np.array([0.0, 0.3, -0.2]), np.zeros(3), 0.0)
    tau, d = _controller(1000.0).step(*args)
    J = KIN.jacobian(q)
    assert np.array_equal(tau, (d.tau_x[0][None, :] @ J)[0])
    assert np.array_equal(tau, d.tau_unsaturated[0])
    assert not d.saturated[0] and np.all(d.shortfall == 0.0)


def test_near_the_wall_at_speed_small_limits_report_a_shortfall():
    # 8 cm from the x3 bound, just outside its wall zone (6.5 cm, which by design asks for
    # more than any limit: see brake_parameters), approaching at 2 m/s
    q = KIN.ik(np.array([0.2, 0.6, 1.22]))
    dq = np.linalg.solve(KIN.jacobian(q), np.array([0.0, 0.0, 2.0]))
    args = (q, dq, np.array([0.2, 0.6, 0.8]), np.zeros(3), np.zeros(3), 0.0)
    tau, d = _controller(20.0).step(*args)
    assert np.all(np.abs(tau) <= 20.0) and d.saturated[0]
    assert np.max(d.shortfall) > 0.0
    tau, d = _controller(1e5).step(*args)
    assert np.all(d.shortfall == 0.0)


def test_keep_out_pushes_radially_away_from_the_singular_cylinder():
    r_min, decel, gain, k = saturation.keep_out_parameters(np.full(3, 100.0), 2.5, 0.3)
    assert r_min == pytest.approx(0.36) and k * saturation.KEEP_OUT_ZONE == pytest.approx(80.0)
    far = np.array([[0.1, 0.6, 0.8]])
    assert np.all(saturation.keep_out_force(far, np.array([[0.0, -1.0, -1.0]]), r_min, decel,
                                            gain, k) == 0.0)
    # at rest half-way into the wall zone: half the wall force, along +(0, x2, x3) / r
    r = r_min + 0.5 * saturation.KEEP_OUT_ZONE
    x = np.array([[0.05, 0.6 * r, 0.8 * r]])
    f = saturation.keep_out_force(x, np.zeros((1, 3)), r_min, decel, gain, k)[0]
    assert f == pytest.approx([0.0, 0.6 * 40.0, 0.8 * 40.0])
    # a fast radial approach from 0.3 m outside the cylinder is braked
    x = np.array([[0.0, 0.0, r_min + 0.3]])
    vmax = np.sqrt(2 * decel * 0.3)
    f = saturation.keep_out_force(x, np.array([[0.0, 0.0, -(vmax + 1.0)]]), r_min, decel,
                                  gain, k)[0]
    assert f == pytest.approx([0.0, 0.0, gain])


def test_spin_brake_only_above_the_speed_and_only_on_revolute_joints():
    speed = saturation.spin_speed(np.array([100.0, 100.0, 400.0]))
    assert speed == pytest.approx(8.0)
    rev = np.array([True, True, False])
    dq = np.array([[7.9, -9.0, 50.0], [-10.0, 0.0, 0.0]])
    tau = saturation.spin_brake(dq, rev, speed)
    assert tau == pytest.approx(np.array([[0.0, 30.0, 0.0], [60.0, 0.0, 0.0]]))


@settings(max_examples=400, deadline=None)
@given(x=arrays(np.float64, 3, elements=st.floats(-1.4, 1.4)),
       dx=arrays(np.float64, 3, elements=st.floats(-6.0, 6.0)),
       dq=arrays(np.float64, 3, elements=st.floats(-12.0, 12.0)),
       tau=arrays(np.float64, 3, elements=st.floats(-150.0, 150.0)))
def test_the_quick_one_robot_test_agrees_with_the_array_path(x, dx, dq, tau):
    kc, lim = np.array([0.25, 1.3, 1.3]), np.full(3, 100.0)
    brake = saturation.brake_parameters(lim, 2.5, kc)
    keep = saturation.keep_out_parameters(lim, 2.5, 0.3)
    spin = saturation.spin_speed(lim)
    X, DX, DQ = x[None], dx[None], dq[None]
    f = saturation.brake_force(X, DX, kc, *brake) + saturation.keep_out_force(X, DX, *keep)
    acts = bool(np.any(f != 0.0) or np.any(saturation.spin_brake(DQ, np.array(
        [True, True, False]), spin) != 0.0) or np.any(np.abs(tau) > lim))
    quick = saturation.any_active_one(x.tolist(), dx.tolist(), dq.tolist(), tau.tolist(),
                                      kc.tolist(), lim.tolist(), brake, keep, spin)
    # the quick test may only err on the safe side (r = 0, where the array path is zero)
    assert quick or not acts
    if np.hypot(x[1], x[2]) > 1e-9:
        assert quick == acts, (quick, acts)


def _yield_case(f_t, xs, push_axes, r_push):
    """A box brake acting on ``push_axes`` (towards the centre) and a keep-out push r_push."""
    box = np.where(push_axes, -np.sign(xs) * 50.0, 0.0)
    r = np.hypot(xs[:, 1], xs[:, 2])
    keep = np.zeros_like(xs)
    keep[:, 1], keep[:, 2] = xs[:, 1] / r * r_push, xs[:, 2] / r * r_push
    return box, keep


@settings(max_examples=300, deadline=None)
@given(f_t=arrays(np.float64, (3, 3), elements=st.floats(-300.0, 300.0)),
       xs=arrays(np.float64, (3, 3), elements=st.floats(0.05, 1.2)),
       signs=arrays(np.bool_, (3, 3)), axes=arrays(np.bool_, (3, 3)),
       r_push=arrays(np.float64, 3, elements=st.sampled_from([0.0, 7.0])))
def test_tracking_yields_to_an_acting_barrier_and_only_then(f_t, xs, signs, axes, r_push):
    xs = np.where(signs, xs, -xs)
    keep_acts = r_push > 0.0
    box, keep = _yield_case(f_t, xs, axes, r_push)
    f = saturation.yield_to_safety(f_t, box, keep)
    # along every acting push the tracking force no longer pulls the other way; where the
    # wall and a box brake on x2 or x3 act at once, the wall comes last (it wins)
    coupled = keep_acts & axes[:, 1:].any(axis=-1)
    assert np.all(np.where(axes & ~coupled[:, None], box * f, 0.0) >= 0.0)
    assert np.all(np.where(axes[:, 0] & coupled, box[:, 0] * f[:, 0], 0.0) >= 0.0)
    n = keep / np.maximum(np.linalg.norm(keep, axis=-1, keepdims=True), 1e-300)
    assert np.all(np.einsum('ni,ni->n', n, f) >= -1e-9 * (1.0 + np.abs(f_t).sum(axis=-1)))
    # untouched where nothing acts, and where the tracking force did not oppose
    idle = ~axes.any(axis=-1) & ~keep_acts
    assert np.array_equal(f[idle], f_t[idle])
    agrees = np.all(np.where(axes, box * f_t >= 0.0, True), axis=-1) & (
        ~keep_acts | (np.einsum('ni,ni->n', n, f_t) >= 0.0)) & ~coupled
    assert np.array_equal(f[agrees], f_t[agrees])
    # coupled: the box axes first, then the wall (an independent re-statement of the order)
    for k in np.flatnonzero(coupled):
        g = np.where(axes[k] & (box[k] * f_t[k] < 0.0), 0.0, f_t[k])
        g = g - min(float(n[k] @ g), 0.0) * n[k]
        assert np.allclose(f[k], g, rtol=0.0, atol=1e-12 * (1.0 + np.abs(f_t[k]).sum()))
    # otherwise it is the smallest change that does it: no admissible force is closer (random
    # admissible candidates around f_t, an independent check of the closed form)
    rng = np.random.default_rng(0)
    for k in np.flatnonzero(~coupled):
        cand = f_t[k] + rng.normal(scale=50.0, size=(400, 3))
        ok = np.all(np.where(axes[k], box[k] * cand >= 0.0, True), axis=-1)
        if keep_acts[k]:
            ok &= cand @ n[k] >= 0.0
        if ok.any():
            best = np.min(np.linalg.norm(cand[ok] - f_t[k], axis=-1))
            assert np.linalg.norm(f[k] - f_t[k]) <= best + 1e-9


def test_the_wall_and_a_box_brake_at_once_the_wall_wins():
    """Review case: box brake -50 on x2, the wall along n = (0, 0.6, 0.8). The wall's
    projection comes last and hands back +4.8 on x2, against the box brake: documented (the
    study measured this order against the alternatives, see yield_to_safety)."""
    f = saturation.yield_to_safety(np.array([[3.0, 0.0, -10.0]]),
                                   np.array([[0.0, -50.0, 0.0]]),
                                   7.0 * np.array([[0.0, 0.6, 0.8]]))
    assert np.allclose(f, [[3.0, 4.8, -3.6]], rtol=0.0, atol=1e-12)
    assert f[0] @ np.array([0.0, 0.6, 0.8]) == pytest.approx(0.0, abs=1e-12)


def test_no_barrier_acting_leaves_tracking_alone():
    f_t = np.array([[10.0, -20.0, 30.0]])
    zero = np.zeros((1, 3))
    assert np.array_equal(saturation.yield_to_safety(f_t, zero, zero), f_t)
    assert np.array_equal(saturation.yield_to_safety(f_t, zero, None), f_t)
