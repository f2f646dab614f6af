"""The metrics of docs/bags.md from recorded arrays (no I/O; vectorised).

Inputs are time series with time along axis 0: t (K,), x, x_ref, tau (K, 3), weight_norms
(K, 3). ``metrics.json`` is a contract; its keys are listed in ``METRIC_KEYS``.
"""

from __future__ import annotations

import numpy as np

__all__ = ['compute_metrics', 'METRIC_KEYS', 'DEFAULT_WINDOW', 'SETTLE_FRACTION']

DEFAULT_WINDOW = 4.0        # the late window: the last 4 s
SETTLE_FRACTION = 0.05      # settled: |z_i| within 0.05 kc_i
METRIC_KEYS = ('scenario', 'duration', 'window', 'rms_z', 'max_abs_z', 'max_abs_x_over_kc',
               'min_barrier_margin', 'peak_tau', 'rms_tau', 'final_weight_norms', 'violations',
               'settling_time')


def _settling(t, absz, band):
    """First time after which |z_i| stays within band_i, per axis, or None."""
    out = []
    for i in range(absz.shape[1]):
        outside = np.flatnonzero(absz[:, i] > band[i])
        if outside.size == 0:
            out.append(float(t[0]))
        elif outside[-1] == absz.shape[0] - 1:
            out.append(None)
        else:
            out.append(float(t[outside[-1] + 1]))
    return out


def compute_metrics(t, x, x_ref, tau, weight_norms, kc, scenario: str = '',
                    window: float = DEFAULT_WINDOW, extra: dict | None = None,
                    center=None) -> dict:
    """The metrics; ``center`` is the box centre c (|x_i - c_i| < kc_i), default 0."""
    t = np.asarray(t, dtype=float)
    x = np.asarray(x, dtype=float)
    x_ref = np.asarray(x_ref, dtype=float)
    tau = np.asarray(tau, dtype=float)
    wn = np.asarray(weight_norms, dtype=float)
    kc = np.asarray(kc, dtype=float)
    if t.size == 0:
        raise ValueError('no samples to compute metrics from: expected at least one')
    z = x - x_ref
    t0 = max(float(t[-1]) - window, float(t[0]))
    late = t >= t0
    absz = np.abs(z)
    c = np.zeros(3) if center is None else np.asarray(center, dtype=float)
    ratio = np.abs(x - c) if np.any(c) else np.abs(x)
    ratio = ratio / kc
    before = wn[~late] if np.any(~late) else wn[:1]
    late_max = np.max(wn[late], axis=0)
    bounded = bool(np.all(np.isfinite(wn)) and
                   np.all(late_max <= 1.5 * np.max(before, axis=0) + 1e-6))
    m = {
        'scenario': scenario,
        'duration': float(t[-1] - t[0]),
        'window': [t0, float(t[-1])],
        'rms_z': np.sqrt(np.mean(z[late] ** 2, axis=0)).tolist(),
        'max_abs_z': np.max(absz[late], axis=0).tolist(),
        'max_abs_x_over_kc': np.max(ratio, axis=0).tolist(),
        'min_barrier_margin': np.min(1.0 - ratio, axis=0).tolist(),
        'peak_tau': np.max(np.abs(tau), axis=0).tolist(),
        'rms_tau': np.sqrt(np.mean(tau ** 2, axis=0)).tolist(),
        'final_weight_norms': wn[-1].tolist(),
        'violations': int(np.count_nonzero(np.any(ratio >= 1.0, axis=1))),
        'settling_time': _settling(t, absz, SETTLE_FRACTION * kc),
        # more keys (welcome: docs/bags.md)
        'samples': int(t.size),
        'kc': kc.tolist(),
        **({'box_center': c.tolist()} if np.any(c) else {}),
        'rms_z_total': float(np.sqrt(np.mean(np.sum(z[late] ** 2, axis=1)))),
        'max_weight_norms': np.max(wn, axis=0).tolist(),
        'weights_bounded': bounded,
    }
    if extra:
        m.update(extra)
    return m
