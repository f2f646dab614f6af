"""Task-space reference trajectories: x_d(t), dx_d(t), ddx_d(t), each (..., 3).

- ``Sinusoid``: x_d = offset + sin_amp sin(w t) + cos_amp cos(w t); the paper's (35) is
  offset [0.2, 0, 0], cos_amp [0, -1, 0], sin_amp [0, 0, 1], w = pi.
- ``Waypoints``: rest-to-rest quintic (minimum-jerk) time law between waypoints; a set-point
  is one waypoint, a line two.
- ``PointTrajectory``: the joint_trajectory_controller semantics used by the controller node:
  points (t_i, x_i, v_i, a_i), quintic Hermite between points, hold the last position with
  zero velocity after the end, and the first point before the start.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from .errors import ReferenceError_
from .validate import axis_vector

__all__ = ['Sinusoid', 'Waypoints', 'PointTrajectory', 'ReferenceManager', 'make_reference',
           'check_inside', 'shifted', 'point_to_point', 'polynomial_peaks',
           'REFERENCE_TYPES']


def _as_t(t):
    return np.asarray(t, dtype=float)[..., None]


@dataclass(frozen=True)
class Sinusoid:
    offset: np.ndarray
    sin_amp: np.ndarray
    cos_amp: np.ndarray
    omega: np.ndarray          # [rad/s] per axis

    def sample(self, t):
        wt = self.omega * _as_t(t)
        s, c = np.sin(wt), np.cos(wt)
        w = self.omega
        x = self.offset + self.sin_amp * s + self.cos_amp * c
        dx = w * (self.sin_amp * c - self.cos_amp * s)
        ddx = -w * w * (self.sin_amp * s + self.cos_amp * c)
        return x, dx, ddx

    def bounds(self, t0, t1):
        """Exact per-axis max |x_d| (the amplitude of the sum of sin and cos)."""
        return np.abs(self.offset) + np.hypot(self.sin_amp, self.cos_amp)


# Hermite bases in the power basis: row i holds the coefficients of s^0..s^n of the basis
# function that multiplies the i-th datum; the data are (p0, h v0, h^2 a0, p1, h v1, h^2 a1)
# for the quintic, (p0, h v0, p1, h v1) for the cubic and (p0, p1) for the linear segment.
_HERMITE = {
    5: np.array([[1, 0, 0, -10, 15, -6], [0, 1, 0, -6, 8, -3], [0, 0, .5, -1.5, 1.5, -.5],
                 [0, 0, 0, 10, -15, 6], [0, 0, 0, -4, 7, -3], [0, 0, 0, .5, -1, .5]], float),
    3: np.array([[1, 0, -3, 2], [0, 1, -2, 1], [0, 0, 3, -2], [0, 0, -1, 1]], float),
    1: np.array([[1, -1], [0, 1]], float),
}


class PointTrajectory:
    """Points (times (K,), x (K,3), v (K,3), a (K,3)) interpolated as joint_trajectory_controller
    does in joint space: quintic when accelerations are given, cubic with velocities only,
    linear with positions only.
    """

    def __init__(self, times, positions, velocities=None, accelerations=None) -> None:
        t = np.asarray(times, dtype=float)
        x = np.asarray(positions, dtype=float)
        if t.ndim != 1 or t.size == 0:
            raise ReferenceError_(f'a trajectory needs at least one point, got times {t!r}')
        if x.shape != (t.size, 3):
            raise ReferenceError_(f'positions must have shape ({t.size}, 3), got {x.shape}')
        self.degree = 1 if velocities is None else (3 if accelerations is None else 5)
        v = np.zeros_like(x) if velocities is None else np.asarray(velocities, dtype=float)
        a = np.zeros_like(x) if accelerations is None else np.asarray(accelerations, dtype=float)
        for name, arr in (('velocities', v), ('accelerations', a)):
            if arr.shape != x.shape:
                raise ReferenceError_(f'{name} must have shape {x.shape}, got {arr.shape}')
        for name, arr in (('time_from_start', t), ('positions', x), ('velocities', v),
                          ('accelerations', a)):
            if not np.all(np.isfinite(arr)):
                raise ReferenceError_(f'{name} must be finite, got {arr.tolist()}')
        if np.any(np.diff(t) <= 0.0):
            raise ReferenceError_(f'time_from_start must increase strictly, got {t.tolist()}')
        self.t, self.x, self.v, self.a = t, x, v, a
        # per segment k: coefficients (n+1, 3) of x(s) = sum_j c_j s^j, s = (t - t_k) / h_k,
        # computed from the points when needed (``_segment_coef``), never kept: a 100,000-point
        # quintic's table is 14 MB, which the controller would hold as long as the trajectory
        # is in force. Built here once, for every segment: checked, its exact peak taken (the
        # box check needs it, and a second build would hold the GIL as long again), dropped.
        if t.size == 1:
            self._peak = _readonly_peak(np.abs(x[0]))
        else:
            h = np.diff(t)[:, None]
            self._h = np.ascontiguousarray(h[:, 0])
            coef = self._coef
            if not np.isfinite(coef).all():
                k = int(np.flatnonzero(~np.isfinite(coef).all(axis=(1, 2)))[0])
                raise ReferenceError_(f'segment {k} (points {k} and {k + 1}) overflows: velocity '
                                      f'x duration or acceleration x duration^2 beyond the range '
                                      f'of a double; expected velocities, accelerations and '
                                      f'durations of a physical motion')
            self._peak = self._peak_of(coef)
            del coef
            # the scalar sample reads single floats: memoryviews give Python floats without
            # a list of K float objects (a 100,000-point tolist holds the GIL for ms, and its
            # objects stay in the interpreter's arenas after the trajectory is gone)
            self._h_list = memoryview(self._h)
            self._t_list = memoryview(np.ascontiguousarray(t))

    def __getstate__(self) -> dict:
        # memoryviews do not pickle or copy: rebuilt from the arrays
        return {k: v for k, v in self.__dict__.items() if k not in ('_t_list', '_h_list')}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        if '_h' in state:
            self._h_list = memoryview(self._h)
            self._t_list = memoryview(np.ascontiguousarray(self.t))

    def _segment_coef(self, k):
        """Power-basis coefficients (..., n+1, 3) of segment(s) ``k`` (an int or an index
        array) from its points: the Hermite basis applied to (p0, h v0, h^2 a0, p1, h v1,
        h^2 a1) (quintic), (p0, h v0, p1, h v1) (cubic) or (p0, p1) (linear)."""
        x, v, a = self.x, self.v, self.a
        k1 = k + 1
        h = self._h[k][..., None]
        with np.errstate(over='ignore', invalid='ignore'):
            data = {5: lambda: [x[k], v[k] * h, a[k] * h * h, x[k1], v[k1] * h, a[k1] * h * h],
                    3: lambda: [x[k], v[k] * h, x[k1], v[k1] * h],
                    1: lambda: [x[k], x[k1]]}[self.degree]()
            return np.einsum('ij,...ic->...jc', _HERMITE[self.degree], np.stack(data, -2))

    @property
    def _coef(self) -> np.ndarray:
        """Every segment's coefficients (K-1, n+1, 3): a temporary, built on each call."""
        return self._segment_coef(np.arange(self.t.size - 1))

    @property
    def end_time(self) -> float:
        return float(self.t[-1])

    def sample(self, t):
        if np.ndim(t) == 0 and self.t.size > 1:
            return self._sample_one(float(t))
        t = np.asarray(t, dtype=float)
        if self.t.size == 1:
            x = np.broadcast_to(self.x[0], t.shape + (3,)).copy()
            return x, np.zeros_like(x), np.zeros_like(x)
        tt = np.clip(t, self.t[0], self.t[-1])
        k = np.clip(np.searchsorted(self.t, tt, side='right') - 1, 0, self.t.size - 2)
        h = self._h[k]
        s = (tt - self.t[k]) / h
        n = self.degree
        j = np.arange(n + 1)
        sp = s[..., None] ** j                                        # s^j
        dsp = np.where(j > 0, j * s[..., None] ** np.maximum(j - 1, 0), 0.0)
        ddsp = np.where(j > 1, j * (j - 1) * s[..., None] ** np.maximum(j - 2, 0), 0.0)
        c = self._segment_coef(k)                                         # (..., n+1, 3)
        x = np.einsum('...j,...jc->...c', sp, c)
        dx = np.einsum('...j,...jc->...c', dsp, c) / h[..., None]
        ddx = np.einsum('...j,...jc->...c', ddsp, c) / (h * h)[..., None]
        outside = ((t < self.t[0]) | (t > self.t[-1]))[..., None]
        # before the first point: hold it; after the last: hold its position, zero velocity
        dx = np.where(outside, 0.0, dx)
        ddx = np.where(outside, 0.0, ddx)
        return x, dx, ddx

    def _sample_one(self, t: float):
        """``sample`` at one time: the same polynomial, without per-element array overhead."""
        t0, tn = self._t_list[0], self._t_list[-1]
        if t <= t0 or t >= tn:
            x = self.x[0] if t <= t0 else self.x[-1]
            if t < t0 or t > tn:
                return x.copy(), np.zeros(3), np.zeros(3)
        k = min(max(bisect.bisect_right(self._t_list, t) - 1, 0), len(self._t_list) - 2)
        h = self._h_list[k]
        s = (t - self._t_list[k]) / h
        n = self.degree
        sp = [s ** j for j in range(n + 1)]
        dsp = [0.0] + [j * sp[j - 1] for j in range(1, n + 1)]
        ddsp = [0.0, 0.0] + [j * (j - 1) * sp[j - 2] for j in range(2, n + 1)]
        # the Hermite data of segment k, (n+1, 3) in _HERMITE's row order, then its
        # coefficients H^T data (as _segment_coef), then the powers of s: the coefficients
        # first, so that a held point's higher ones are exactly 0 and it samples exactly
        # (powers @ H^T first gives weights that sum to 1 only to the last bit: a jitter)
        d = np.empty((n + 1, 3))
        step = (n + 1) // 2
        d[0::step] = self.x[k:k + 2]
        if n >= 3:
            d[1::step] = self.v[k:k + 2] * h
        if n == 5:
            d[2::step] = self.a[k:k + 2] * h * h
        c = np.einsum('ij,ic->jc', _HERMITE[n], d)
        basis = np.array([sp, dsp, ddsp]) @ c                    # (3, 3): x, h dx, h^2 ddx
        return basis[0], basis[1] / h, basis[2] / (h * h)

    @property
    def peak(self) -> np.ndarray:
        """Exact per-axis max |x_d| over the whole trajectory (read-only (3,)), computed at
        construction from the coefficient table the overflow check builds (``_peak_of``)."""
        return self._peak

    def _peak_of(self, coef: np.ndarray, center=None) -> np.ndarray:
        """The extrema of each segment's polynomial (``coef``: (K-1, n+1, 3), x - ``center``
        when one is given): its end points and the roots of its derivative in [0, 1]; see
        ``polynomial_peaks``. Before the first point and after the last, the trajectory holds a
        point, so nothing else can be larger.
        """
        # (n+1, K*3): the powers first, then segment-major, axis-minor
        polys = coef.transpose(1, 0, 2).reshape(self.degree + 1, -1)
        x = self.x
        if center is not None:
            # in place: ``coef`` must be a temporary (``_coef`` builds one per call), since
            # with one segment the reshape is a view of it (a copy would cost 14 MB per
            # 100,000 points)
            polys[0] -= np.tile(center, self.t.size - 1)
            x = x - center
        at_points = np.abs(x).max(axis=0)
        floor = np.tile(at_points, self.t.size - 1)              # the same axis, every segment
        per = polynomial_peaks(polys, floor).reshape(-1, 3)
        return _readonly_peak(np.maximum(per.max(axis=0), at_points))

    def peak_about(self, center) -> np.ndarray:
        """Per-axis max |x_d - c|, exact as ``peak``, cached per centre (the first call, in
        the thread that accepts a trajectory, pays for it; the control sample reuses it)."""
        key = tuple(float(v) for v in np.asarray(center, dtype=float))
        if not any(key):
            return self.peak
        cache = self.__dict__.setdefault('_peak_about', {})
        if key not in cache:
            # one more build of the table, shifted in place of a shifted copy of the points
            c = np.array(key)
            cache[key] = (_readonly_peak(np.abs(self.x[0] - c)) if self.t.size == 1 else
                          self._peak_of(self._coef, c))
        return cache[key]

    def bounds(self, t0=None, t1=None) -> np.ndarray:
        """Per-axis max |x_d| over the whole trajectory: ``peak``, exact and cached."""
        return self.peak


def _readonly_peak(peak) -> np.ndarray:
    # NaN (no bound) counts as infinite, so nothing can pass a check with it
    peak = np.where(np.isnan(peak), np.inf, np.asarray(peak, dtype=float))
    peak.setflags(write=False)
    return peak


# Bernstein basis of degree n from the power basis: b = B_n @ c, B_n[i, j] = C(i, j) / C(n, j)
def _bernstein_matrix(n: int) -> np.ndarray:
    return np.array([[math.comb(i, j) / math.comb(n, j) if j <= i else 0.0
                      for j in range(n + 1)] for i in range(n + 1)])


_BERNSTEIN = {n: _bernstein_matrix(n) for n in range(6)}
_EPS = np.finfo(float).eps


def _horner(c: np.ndarray, s: np.ndarray) -> np.ndarray:
    """p(s) for rows c (M, n+1) of power-basis coefficients at points s (M, r)."""
    acc = np.broadcast_to(c[:, -1:], s.shape).copy()
    for j in range(c.shape[1] - 2, -1, -1):
        acc = acc * s + c[:, j:j + 1]
    return acc


def _derivative_roots(d: np.ndarray) -> np.ndarray:
    """Real parts of the roots of the rows d (M, m+1) (power basis), as (M, m); NaN fills.

    Companion-matrix eigenvalues, batched, per effective degree (a negligible leading
    coefficient lowers the degree; the caller polishes the roots on the full polynomial).
    """
    m_rows, m = d.shape[0], d.shape[1] - 1
    out = np.full((m_rows, max(m, 1)), np.nan)
    scale = np.max(np.abs(d), axis=1)
    tiny = np.abs(d) <= 1e-13 * scale[:, None]
    # effective degree: the highest power whose coefficient is not negligible
    deg = np.where(tiny.all(axis=1), 0, m - np.argmax(~tiny[:, ::-1], axis=1))
    for k in range(1, m + 1):
        rows = np.flatnonzero(deg == k)
        if rows.size == 0:
            continue
        lead = d[rows, k]
        if k == 1:
            out[rows, 0] = -d[rows, 0] / lead
            continue
        comp = np.zeros((rows.size, k, k))
        comp[:, 0, :] = -d[rows, k - 1::-1] / lead[:, None]     # monic, highest power first
        comp[:, np.arange(1, k), np.arange(k - 1)] = 1.0
        out[rows, :k] = np.linalg.eigvals(comp).real
    return out


def polynomial_peaks(c: np.ndarray, floor: np.ndarray | float | None = None) -> np.ndarray:
    """max over s in [0, 1] of |p(s)|, p(s) = sum_j c[j] s^j, for c of shape (n+1, M).

    (The ``numpy.polynomial`` convention: the first axis holds the powers.) The candidates
    are the end points and every root of p' in [0, 1], and the result is raised by a bound
    on the rounding of a polynomial evaluation, so that no evaluation of p on [0, 1]
    exceeds it. O(M): only polynomials whose maximum may lie inside (p' changes sign: its
    Bernstein coefficients do) need roots. With ``floor`` (M,), a polynomial that provably
    stays <= floor (sum |c_j|, or the convex hull of its Bernstein coefficients) is not
    searched either; its result is then that bound, still an upper bound, and only
    max(result, floor) is exact, which is all a caller taking a maximum needs.
    """
    c = np.ascontiguousarray(c, dtype=float)
    n = c.shape[0] - 1
    abs_sum, end1 = np.abs(c[0]), c[0].copy()
    for j in range(1, n + 1):
        abs_sum += np.abs(c[j])
        end1 += c[j]
    # rounding of a degree-n evaluation at s in [0, 1] (Higham's gamma_2n, with room)
    margin = 4.0 * (n + 1) * _EPS * abs_sum
    peak = np.maximum(np.abs(c[0]), np.abs(end1))
    rows = np.arange(peak.size)
    if floor is not None:
        # |p| <= sum |c_j| on [0, 1]: where that is <= floor, it is the (upper) bound
        floor = np.broadcast_to(np.asarray(floor, dtype=float), peak.shape)
        low = abs_sum <= floor
        peak[low] = abs_sum[low]
        rows = np.flatnonzero(~low)
    if n < 2 or rows.size == 0:
        return peak + margin
    cr = c[:, rows]
    if floor is not None:       # ... and so is the convex hull of the Bernstein coefficients
        hull = np.max(np.abs(_BERNSTEIN[n] @ cr), axis=0)
        low = hull <= floor[rows]
        peak[rows[low]] = np.maximum(peak[rows[low]], hull[low])
        rows, cr = rows[~low], cr[:, ~low]
    d = cr[1:] * np.arange(1, n + 1)[:, None]                  # p' in the power basis
    db = _BERNSTEIN[n - 1] @ d                                 # ... in the Bernstein basis
    # p' of one sign on [0, 1] (all its Bernstein coefficients are): the ends hold the max
    inside = (db.min(axis=0) < 0.0) & (db.max(axis=0) > 0.0)
    rows, cr, d = rows[inside], cr[:, inside], d[:, inside]
    if rows.size:
        cr, dr = cr.T, d.T                                       # (M', n+1), (M', n)
        raw = np.clip(np.nan_to_num(_derivative_roots(dr), nan=0.0), 0.0, 1.0)
        ddr = dr[:, 1:] * np.arange(1, n)                        # p''
        s = raw
        for _ in range(3):                                      # Newton polish on p'
            num, den = _horner(dr, s), _horner(ddr, s)
            ok = np.abs(num) < 0.5 * np.abs(den)                # a step shorter than 1/2
            s = np.clip(s - np.where(ok, num / np.where(ok, den, 1.0), 0.0), 0.0, 1.0)
        s = np.concatenate([raw, s], axis=1)      # every candidate is a point of [0, 1]
        inner = np.max(np.abs(_horner(cr, s)), axis=1)
        peak[rows] = np.maximum(peak[rows], inner)
    return peak + margin


class Waypoints(PointTrajectory):
    """Rest-to-rest minimum-jerk segments through waypoints at the given times."""

    def __init__(self, times, positions) -> None:
        x = np.asarray(positions, dtype=float)
        zero = np.zeros_like(x)
        super().__init__(times, x, zero, zero)


class ReferenceManager:
    """The active task-space reference of the controller, with JTC replacement semantics.

    ``add(start_ns, traj)``: a trajectory replaces the active one from its start time on;
    ``start_ns=None`` (a zero stamp) means now, i.e. the time of the latest (or, before any,
    the next) sample. ``sample(t_ns)`` returns (x_d, dx_d, ddx_d); after the end of the last
    trajectory its last position is held with zero velocity.
    """

    def __init__(self) -> None:
        self._segments: list[tuple[int, PointTrajectory]] = []
        self._early: list[tuple[int | None, PointTrajectory]] = []   # before the first sample
        self._last_t: int | None = None

    @property
    def active(self) -> bool:
        return bool(self._segments or self._early)

    def add(self, start_ns: int | None, traj: PointTrajectory) -> None:
        if self._last_t is None:
            # "now" is not known before the first sample: keep the arrival order and replay
            self._early.append((start_ns, traj))
            return
        self._insert(self._last_t if start_ns is None else start_ns, traj)

    def _insert(self, start_ns: int, traj: PointTrajectory) -> None:
        # a trajectory replaces whatever was to follow from its start time on
        self._segments = [(s, tr) for s, tr in self._segments if s < start_ns]
        self._segments.append((start_ns, traj))

    def sample(self, t_ns: int):
        if self._last_t is None:
            for start, traj in self._early:
                self._insert(t_ns if start is None else start, traj)
            self._early.clear()
        self._last_t = t_ns
        if not self._segments:
            raise ReferenceError_('x_ref: no reference received yet')
        k = 0
        for i, (s, _) in enumerate(self._segments):
            if s <= t_ns:
                k = i
        # drop segments that a later one has replaced for good
        if k > 0:
            self._segments = self._segments[k:]
        s, traj = self._segments[0]
        return traj.sample((t_ns - s) * 1e-9)

    def bounds(self, center=None) -> np.ndarray:
        """Per-axis max |x_d - c| over every stored trajectory (zeros when there is none);
        c = ``center``, default 0. Cached per trajectory (``PointTrajectory.peak_about``)."""
        trajs = [t for _, t in self._segments] + [t for _, t in self._early]
        if not trajs:
            return np.zeros(3)
        if center is None or not np.any(center):
            return np.max([t.bounds() for t in trajs], axis=0)
        return np.max([t.peak_about(center) for t in trajs], axis=0)


def shifted(ref, center):
    """The same reference seen from ``center`` (x_d - c): for the bounds of a centred box."""
    c = np.asarray(center, dtype=float)
    if not np.any(c):
        return ref
    if isinstance(ref, Sinusoid):
        return Sinusoid(ref.offset - c, ref.sin_amp, ref.cos_amp, ref.omega)
    if isinstance(ref, Waypoints):
        return Waypoints(ref.t, ref.x - c)
    if isinstance(ref, PointTrajectory):
        return PointTrajectory(ref.t, ref.x - c, None if ref.degree == 1 else ref.v,
                               ref.a if ref.degree == 5 else None)
    raise TypeError(f'cannot shift a {type(ref).__name__}')


def check_inside(ref, kc, t0: float = 0.0, t1: float = 0.0, center=None) -> None:
    """Raise ReferenceError_ unless |x_d,i - c_i| < kc_i everywhere (the iBLF needs it)."""
    centred = center is not None and np.any(np.asarray(center) != 0.0)
    if centred and isinstance(ref, PointTrajectory):
        peak = ref.peak_about(center)          # cached; no shifted copy to build
    else:
        peak = (shifted(ref, center) if centred else ref).bounds(t0, t1)
    kc = np.asarray(kc, dtype=float)
    outside = ~(peak < kc)                     # NaN counts as outside
    if np.any(outside):
        axes = [int(i) + 1 for i in np.flatnonzero(outside)]
        if centred:
            raise ReferenceError_(f'reference leaves the constraint set on axis {axes}: max '
                                  f'|x_d - c| = {peak.tolist()}, expected < kc = {kc.tolist()} '
                                  f'(box_center c = {np.asarray(center).tolist()})')
        raise ReferenceError_(f'reference leaves the constraint set on axis {axes}: max |x_d| = '
                              f'{peak.tolist()}, expected < kc = {kc.tolist()}')


def point_to_point(p0, v0, a0, goal, max_velocity: float, max_acceleration: float,
                   samples: int = 201) -> PointTrajectory:
    """A smooth move from the state (p0, v0, a0) of the current reference to rest at ``goal``.

    One quintic segment (continuous position, velocity and acceleration at the start), whose
    duration T is the shortest, on a 10 % ladder from the rest-to-rest bound
    T0 = max(1.875 D / v_max, sqrt(5.774 D / a_max)), with |dx_d| <= v_max and |ddx_d| <= a_max
    (Euclidean norms, checked on ``samples`` points); a start already faster than a limit
    keeps that limit at its own speed (it can only slow down from there).
    """
    p0, v0, a0, goal = (np.asarray(v, dtype=float) for v in (p0, v0, a0, goal))
    if not (max_velocity > 0.0 and max_acceleration > 0.0):
        raise ReferenceError_(f'max_velocity and max_acceleration must be > 0, got '
                              f'{max_velocity!r}, {max_acceleration!r}')
    dist = float(np.linalg.norm(goal - p0))
    vmax = max(max_velocity, float(np.linalg.norm(v0)))
    amax = max(max_acceleration, float(np.linalg.norm(a0)))
    T = max(1.875 * dist / vmax, math.sqrt(5.7735 * dist / amax), 1e-3)
    ts = np.linspace(0.0, 1.0, samples)
    zero = np.zeros(3)
    for _ in range(200):
        traj = PointTrajectory([0.0, T], [p0, goal], [v0, zero], [a0, zero])
        _, v, a = traj.sample(ts * T)
        if np.max(np.linalg.norm(v, axis=1)) <= vmax * (1 + 1e-9) and \
                np.max(np.linalg.norm(a, axis=1)) <= amax * (1 + 1e-9):
            return traj
        T *= 1.1
    return traj                                   # pragma: no cover - 1.1^200 T0


REFERENCE_TYPES = ('sinusoid', 'waypoints')


def make_reference(spec: Mapping):
    """Build a reference from the ``reference`` node's parameters (see config/)."""
    kind = spec.get('type', 'sinusoid')
    if kind == 'sinusoid':
        return Sinusoid(offset=axis_vector('offset', spec.get('offset', [0.0] * 3)),
                        sin_amp=axis_vector('sin_amplitude', spec.get('sin_amplitude', [0.0] * 3)),
                        cos_amp=axis_vector('cos_amplitude', spec.get('cos_amplitude', [0.0] * 3)),
                        omega=axis_vector('omega', spec.get('omega', [0.0] * 3)))
    if kind == 'waypoints':
        times = np.asarray(spec.get('waypoint_times', []), dtype=float)
        flat = np.asarray(spec.get('waypoints', []), dtype=float)
        if flat.size != 3 * times.size or times.size == 0:
            raise ReferenceError_(f'waypoints must hold 3 numbers per entry of waypoint_times '
                                  f'({times.size} times), got {flat.size} numbers')
        return Waypoints(times, flat.reshape(-1, 3))
    raise ReferenceError_(f'reference type must be one of {REFERENCE_TYPES}, got {kind!r}')
