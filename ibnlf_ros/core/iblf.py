"""Integral barrier Lyapunov functional (iBLF) math of the paper, per task axis.

Symbols (paper -> code), all elementwise on arrays of any broadcastable shape:

- k_c -> ``kc``: constraint half-width, the axis must satisfy |x| < kc;
- x, x_d -> ``x``, ``xd``: measured and desired position; z = x - x_d (4);
- f(u) = atanh(u / kc);
- A(x, x_d) = (f(x) - f(x_d)) / (x - x_d), the divided difference of f;
- rho = kc * A, equation (11), whose z -> 0 limit is (12);
- rho_bar = rho * (kc^2 - x^2) / kc^2, the factor of x_d-dot in the virtual control (13);
- phi = kc^2 z / (kc^2 - x^2), the barrier term (18);
- V, the iBLF value (6).

Numerics.  Every divided difference is 0/0 at z = 0 and loses digits near it.  Everything
here is written in terms of

    w = tanh(f(x) - f(x_d)) = z kc / D,   D = kc^2 - x x_d,

(from atanh(a) - atanh(b) = atanh((a - b) / (1 - a b))), with D computed as a sum of two
non-negative terms so that it never cancels.  Then, with L(w) = atanh(w) / w and
T(w) = (atanh(w) - w) / w^3 (both smooth, T evaluated by its series for small w):

    A        = L kc / D
    dA/dx    = (c L - w T) kc^2 / (D (kc^2 - x^2)),     c = x / kc
    dA/dx_d  = (b L + w T) kc^2 / (D (kc^2 - x_d^2)),   b = x_d / kc

For |w| > 1/2 (far from z = 0) atanh(w) itself is taken from the difference f(x) - f(x_d),
computed with kc - |u| formed exactly, so that accuracy holds up to the barrier.
"""

from __future__ import annotations

import math

import numpy as np


class _NumpyOps:
    """Elementwise operations on arrays (batches, vectors)."""
    abs = staticmethod(np.abs)
    sign = staticmethod(np.sign)
    log1p = staticmethod(np.log1p)
    atanh = staticmethod(np.arctanh)
    where = staticmethod(np.where)


class _ScalarOps:
    """The same operations on Python floats: the fast path of one axis of one robot.

    Both branches of every ``where`` are evaluated, as with numpy, so each discarded branch
    is kept finite by construction (see ``_T`` and ``_pieces``).
    """
    abs = staticmethod(abs)
    log1p = staticmethod(math.log1p)
    atanh = staticmethod(math.atanh)

    @staticmethod
    def sign(v):
        return math.copysign(1.0, v) if v else 0.0

    @staticmethod
    def where(c, a, b):
        return a if c else b


NP = _NumpyOps()
SCALAR = _ScalarOps()

__all__ = [
    'f', 'divided_difference', 'rho', 'rho_bar', 'rho_bar_partials',
    'virtual_control', 'virtual_control_rate', 'barrier_term', 'iblf_value', 'axis_terms',
    'axis_terms_one',
]

_W_BRANCH = 0.5     # |w| above this: atanh(w) from f(x) - f(xd)
_SERIES = 0.03      # |w| below this: series for T(w); above, the direct form loses < 4 digits
_N_SERIES = 7       # terms of T for |w| < 0.03: (9e-4)**7 is far below double precision


def f(u: np.ndarray, kc: np.ndarray, ops=NP) -> np.ndarray:
    """f(u) = atanh(u / kc), accurate up to the barrier (kc - |u| is formed exactly)."""
    au = ops.abs(u)
    # atanh(a) = 0.5 log1p(2a / (1 - a)) with 1 - a = (kc - |u|) / kc
    return ops.sign(u) * 0.5 * ops.log1p(2.0 * au / (kc - au))


def _series_T(w2: np.ndarray) -> np.ndarray:
    """T(w) = (atanh(w) - w) / w^3 = sum_n w^(2n) / (2n + 3), by Horner in w^2."""
    acc = 0.0 * w2
    for n in range(_N_SERIES - 1, -1, -1):
        acc = acc * w2 + 1.0 / (2 * n + 3)
    return acc


def _T(w: np.ndarray, F: np.ndarray | None = None, ops=NP) -> np.ndarray:
    """T(w) = (atanh(w) - w) / w^3 for |w| < 1: series below 0.1, direct above.

    ``F`` is atanh(w) when the caller has it already.
    """
    small = ops.abs(w) < _SERIES
    wd = ops.where(small, 1.0, w)                 # keeps the discarded branch finite
    # (where small, the direct branch is discarded: any finite value will do)
    Fd = ops.atanh(ops.where(small, 0.5, w)) if F is None else F
    return ops.where(small, _series_T(w * w), (Fd - wd) / (wd * wd * wd))


def _g(u: np.ndarray) -> np.ndarray:
    """g(u) = log1p(u) - u for |u| < 1, without cancellation near 0.

    With s = u / (2 + u), log1p(u) = 2 atanh(s), so g = -u^2 / (2 + u) + 2 s^3 T(s).
    """
    s = u / (2.0 + u)
    return -u * u / (2.0 + u) + 2.0 * s * s * s * _T(s)


def _pieces(x, xd, kc, ops=NP):
    """Return (w, D, L, T, F) for the accurate forms; see the module docstring."""
    z = x - xd
    # D = kc^2 - x xd as a sum of two non-negative terms (no cancellation):
    #   z >= 0: (kc - x)(kc + xd) + kc z;   z < 0: (kc - xd)(kc + x) - kc z
    kz_ = kc * ops.abs(z)
    D = ops.where(z >= 0.0, (kc - x) * (kc + xd), (kc - xd) * (kc + x)) + kz_
    w = z * kc / D
    near = ops.abs(w) <= _W_BRANCH
    F = ops.where(near, ops.atanh(ops.where(near, w, 0.0)), f(x, kc, ops) - f(xd, kc, ops))
    zero = w == 0.0
    L = ops.where(zero, 1.0, F / ops.where(zero, 1.0, w))
    return w, D, L, _T(w, F, ops), F


def divided_difference(x, xd, kc) -> np.ndarray:
    """A(x, xd) = (f(x) - f(xd)) / (x - xd), with A(xd, xd) = f'(xd)."""
    _, D, L, _, _ = _pieces(x, xd, kc)
    return L * kc / D


def rho(x, xd, kc) -> np.ndarray:
    """rho = kc A, equation (11); equals kc^2 / (kc^2 - xd^2) at z = 0, equation (12)."""
    return kc * divided_difference(x, xd, kc)


def rho_bar(x, xd, kc) -> np.ndarray:
    """rho_bar = rho (kc^2 - x^2) / kc^2 = (kc^2 - x^2) A / kc."""
    return (kc - x) * (kc + x) * divided_difference(x, xd, kc) / kc


def rho_bar_partials(x, xd, kc):
    """Return (rho_bar, d rho_bar / dx, d rho_bar / dxd), all accurate near z = 0."""
    x = np.asarray(x, dtype=float)
    xd = np.asarray(xd, dtype=float)
    kc = np.asarray(kc, dtype=float)
    return _rho_bar_partials_from(x, xd, kc, _pieces(x, xd, kc))


def _rho_bar_partials_from(x, xd, kc, pieces):
    w, D, L, T, _ = pieces
    A = L * kc / D
    ex = (kc - x) * (kc + x)            # kc^2 - x^2
    exd = (kc - xd) * (kc + xd)         # kc^2 - xd^2
    rb = ex * A / kc
    # d rho_bar/dx = (-2 x A + (kc^2 - x^2) dA/dx) / kc, where
    # (kc^2 - x^2) dA/dx = (c L - w T) kc^2 / D and c = x / kc
    drb_dx = (-2.0 * x * A + (x * L - kc * w * T) * kc / D) / kc
    # d rho_bar/dxd = (kc^2 - x^2) dA/dxd / kc, dA/dxd = (b L + w T) kc^2 / (D (kc^2 - xd^2))
    drb_dxd = ex * (xd * L + kc * w * T) / (D * exd)
    return rb, drb_dx, drb_dxd


def virtual_control(x, xd, dxd, kc, kz) -> np.ndarray:
    """alpha = -kz z + dxd rho_bar, equation (13)."""
    return -kz * (np.asarray(x) - xd) + dxd * rho_bar(x, xd, kc)


def virtual_control_rate(x, dx, xd, dxd, ddxd, kc, kz):
    """Return (alpha, alpha_dot), alpha_dot analytic (never a finite difference).

    alpha_dot = -kz (dx - dxd) + ddxd rho_bar + dxd (d rho_bar/dx dx + d rho_bar/dxd dxd)
    """
    rb, drb_dx, drb_dxd = rho_bar_partials(x, xd, kc)
    alpha = -kz * (x - xd) + dxd * rb                                   # (13)
    dalpha = -kz * (dx - dxd) + ddxd * rb + dxd * (drb_dx * dx + drb_dxd * dxd)
    return alpha, dalpha


def barrier_term(x, xd, kc) -> np.ndarray:
    """phi = kc^2 z / (kc^2 - x^2), equation (18)."""
    return kc * kc * (np.asarray(x) - xd) / ((kc - x) * (kc + x))


def iblf_value(x, xd, kc) -> np.ndarray:
    """V = int_0^z s kc^2 / (kc^2 - (s + xd)^2) ds, equation (6), for monitoring.

    Closed form (kc^2/2) ln((kc^2 - xd^2)/(kc^2 - x^2)) - kc xd (f(x) - f(xd)); with
    1 + b w = (kc^2 - xd^2)/D and 1 - c w = (kc^2 - x^2)/D it becomes
    V / kc^2 = (g(b w) - g(-c w)) / 2 + w^2 (1 - b c) / 2 - b w^3 T(w),  g(u) = log1p(u) - u,
    which keeps its digits as z -> 0.
    """
    x = np.asarray(x, dtype=float)
    xd = np.asarray(xd, dtype=float)
    kc = np.asarray(kc, dtype=float)
    return _iblf_from(x, xd, kc, _pieces(x, xd, kc))


def _iblf_from(x, xd, kc, pieces):
    w, D, _, T, F = pieces
    b = xd / kc
    c = x / kc
    k2 = kc * kc
    near = np.abs(w) <= _W_BRANCH
    wn = np.where(near, w, 0.0)                    # keeps the discarded branch finite
    g = _g(np.stack([b * wn, -c * wn]))
    v_near = k2 * (0.5 * (g[0] - g[1]) + 0.5 * w * w * (D / k2) - b * w ** 3 * T)
    ex = (kc - x) * (kc + x)
    exd = (kc - xd) * (kc + xd)
    v_far = 0.5 * k2 * np.log(exd / ex) - kc * xd * F
    return np.where(near, v_near, v_far)


def axis_terms(x, dx, xd, dxd, ddxd, kc, kz, ops=NP):
    """Everything the control law needs per axis, from one evaluation of the pieces.

    Returns (alpha (13), alpha_dot, phi (18)). V (6) is for monitoring: ``iblf_value``.
    Arrays by default; ``ops=SCALAR`` evaluates the very same expressions on Python floats.
    """
    pieces = _pieces(x, xd, kc, ops)
    rb, drb_dx, drb_dxd = _rho_bar_partials_from(x, xd, kc, pieces)
    z = x - xd
    alpha = -kz * z + dxd * rb                                                     # (13)
    dalpha = -kz * (dx - dxd) + ddxd * rb + dxd * (drb_dx * dx + drb_dxd * dxd)
    phi = kc * kc * z / ((kc - x) * (kc + x))                                      # (18)
    return alpha, dalpha, phi


_SERIES_COEFFS = tuple(1.0 / (2 * n + 3) for n in range(_N_SERIES - 1, -1, -1))


def _f_one(u: float, kc: float) -> float:
    """``f`` on floats."""
    au = abs(u)
    sign = math.copysign(1.0, u) if u else 0.0
    return sign * 0.5 * math.log1p(2.0 * au / (kc - au))


def axis_terms_one(x: float, dx: float, xd: float, dxd: float, ddxd: float, kc: float,
                   kz: float) -> tuple[float, float, float]:
    """``axis_terms(..., ops=SCALAR)`` for one axis, with each ``where`` as an ``if``: the
    expressions of the branch taken, in the same order, so the result is the same to the last
    bit (test_iblf checks it), without evaluating the branch that is thrown away. The node's
    step calls it three times a sample."""
    # _pieces
    z = x - xd
    kz_ = kc * abs(z)
    D = ((kc - x) * (kc + xd) if z >= 0.0 else (kc - xd) * (kc + x)) + kz_
    w = z * kc / D
    aw = abs(w)
    F = math.atanh(w) if aw <= _W_BRANCH else _f_one(x, kc) - _f_one(xd, kc)
    L = 1.0 if w == 0.0 else F / w
    if aw < _SERIES:                                   # _T: the series in w^2
        w2 = w * w
        T = 0.0 * w2
        for a in _SERIES_COEFFS:
            T = T * w2 + a
    else:
        T = (F - w) / (w * w * w)
    # _rho_bar_partials_from
    A = L * kc / D
    ex = (kc - x) * (kc + x)
    exd = (kc - xd) * (kc + xd)
    rb = ex * A / kc
    drb_dx = (-2.0 * x * A + (x * L - kc * w * T) * kc / D) / kc
    drb_dxd = ex * (xd * L + kc * w * T) / (D * exd)
    # axis_terms
    alpha = -kz * z + dxd * rb                                                     # (13)
    dalpha = -kz * (dx - dxd) + ddxd * rb + dxd * (drb_dx * dx + drb_dxd * dxd)
    phi = kc * kc * z / ((kc - x) * (kc + x))                                      # (18)
    return alpha, dalpha, phi
