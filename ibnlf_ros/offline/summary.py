"""The per-run summary of a batch of runs (``log['summary']``) and the figures studies read.

``RunSummary`` accumulates, sample by sample, the sums, peaks and counts of N runs at once
(``update``) and gives the summary dict of ``simulate_batch`` (``finalise``); the compiled
engine builds the same dict from its own accumulators (``RunSummary.from_engine``), so the
keys and what each holds are defined here once. ``figures`` reduces a summary to the per-run
figures every study table reads (RMS |z|, the late RMS, max |z|, violations, the minimum
barrier margin, the peak and RMS effort, the time the law asked for more than the limits).
"""

from __future__ import annotations

import numpy as np

__all__ = ['RunSummary', 'KEYS', 'FIGURES', 'figures', 'concatenate']

# the keys of a summary, in this order (the extras of simulate_batch follow them)
KEYS = ('violations', 'max_abs_x_over_kc', 'peak_tau', 'peak_shortfall', 'max_weight_norms',
        'sum_sq_z_late', 'late_samples', 'sum_sq_z', 'max_norm_z', 'sum_sq_tau',
        'limited_samples', 'samples')
# the per-run figures of ``figures``
FIGURES = ('rms_z', 'rms_z_late', 'max_z', 'violations', 'min_margin', 'peak_tau', 'rms_tau',
           'saturation_time')


class RunSummary:
    """Sums, peaks and counts of N runs over their control samples.

    Per run: ``violations`` (samples with |x_i - c_i| >= kc_i on some axis, true position),
    (N, 3) ``max_abs_x_over_kc``, (N, joints) ``peak_tau`` = max |tau| and
    ``peak_shortfall``, (N, 3) ``max_weight_norms``, sums of squares of z per axis over the
    samples from ``late_from`` on (``sum_sq_z_late``, their count ``late_samples``, the same
    for every run), of |z|^2 (``sum_sq_z``) and of |tau|^2 (``sum_sq_tau``), ``max_norm_z``
    = max |z|, ``limited_samples`` (the law asked for more than the effort limit) and
    ``samples`` (control samples: a lost state is none).
    """

    def __init__(self, n: int, joints: int, late_from: float) -> None:
        self.late_from = late_from
        self.violations = np.zeros(n, dtype=int)
        self.max_abs_x_over_kc = np.zeros((n, 3))
        self.peak_tau = np.zeros((n, joints))
        self.peak_shortfall = np.zeros((n, joints))
        self.max_weight_norms = np.zeros((n, 3))
        self.sum_sq_z_late = np.zeros((n, 3))
        self.late_samples = 0
        self.sum_sq_z = np.zeros(n)
        self.max_norm_z = np.zeros(n)
        self.sum_sq_tau = np.zeros(n)
        self.limited_samples = np.zeros(n, dtype=int)
        self.samples = np.zeros(n, dtype=int)

    def update(self, t: float, z, tau, ratio, shortfall, weight_norms, limited) -> None:
        """One control sample at time ``t`` of every run: z (N, 3), tau (N, joints), ratio =
        |x - c| / kc (N, 3) of the true position, shortfall (N, joints), weight_norms (N, 3),
        limited (N,) bool: the law asked for more than the effort limit."""
        nz2 = np.sum(z * z, axis=-1)
        self.sum_sq_z += nz2
        np.maximum(self.max_norm_z, np.sqrt(nz2), out=self.max_norm_z)
        self.sum_sq_tau += np.sum(tau * tau, axis=-1)
        self.limited_samples += limited
        self.samples += 1
        self.violations += np.any(ratio >= 1.0, axis=-1)
        np.maximum(self.max_abs_x_over_kc, ratio, out=self.max_abs_x_over_kc)
        np.maximum(self.peak_tau, np.abs(tau), out=self.peak_tau)
        np.maximum(self.peak_shortfall, shortfall, out=self.peak_shortfall)
        np.maximum(self.max_weight_norms, weight_norms, out=self.max_weight_norms)
        if t >= self.late_from:
            self.sum_sq_z_late += z * z
            self.late_samples += 1

    def finalise(self, **extra) -> dict:
        """The summary dict: ``KEYS`` in order, then ``extra`` (track_x, step_seconds, ...)."""
        out = {k: getattr(self, k) for k in KEYS}
        out.update(extra)
        return out

    @classmethod
    def from_engine(cls, sums, peaks, counts, late_samples: int, samples: int) -> RunSummary:
        """The summary of the compiled engine's accumulators: ``sums`` (2, N, 3) = [sum of
        z^2 per axis late, [|z|^2, |tau|^2, -]], ``peaks`` (6, N, 3) = [|x|/kc, |tau|,
        shortfall, weight norms, [|z|, -, -], -], ``counts`` (2, N) = [violations, limited]
        (the layout of ``engine.c``); every run has ``samples`` samples."""
        s = cls.__new__(cls)
        n = counts.shape[1]
        s.late_from = None
        s.violations = counts[0].copy()
        s.max_abs_x_over_kc = peaks[0]
        s.peak_tau = peaks[1]
        s.peak_shortfall = peaks[2]
        s.max_weight_norms = peaks[3]
        s.sum_sq_z_late = sums[0]
        s.late_samples = int(late_samples)
        s.sum_sq_z = sums[1, :, 0].copy()
        s.max_norm_z = peaks[4, :, 0].copy()
        s.sum_sq_tau = sums[1, :, 1].copy()
        s.limited_samples = counts[1].copy()
        s.samples = np.full(n, samples)
        return s


def figures(summary: dict, dt: float) -> dict:
    """The per-run figures (``FIGURES``, arrays (N,)) of a summary; ``dt`` the sample [s].

    rms_z = sqrt(mean |z|^2) over the run, rms_z_late over the late window (the last 4 s),
    max_z = max |z|, violations (samples), min_margin = 1 - max_{t,i} |x_i - c_i| / kc_i,
    peak_tau = max_{t,j} |tau_j|, rms_tau = sqrt(mean |tau|^2), saturation_time = the time the
    law asked for more than the limits [s].
    """
    s = summary
    k = s['samples']
    return {
        'rms_z': np.sqrt(s['sum_sq_z'] / k),
        'rms_z_late': np.sqrt(np.sum(s['sum_sq_z_late'], axis=1) / max(s['late_samples'], 1)),
        'max_z': s['max_norm_z'],
        'violations': s['violations'],
        'min_margin': 1.0 - np.max(s['max_abs_x_over_kc'], axis=1),
        'peak_tau': np.max(s['peak_tau'], axis=1),
        'rms_tau': np.sqrt(s['sum_sq_tau'] / k),
        'saturation_time': s['limited_samples'] * dt,
    }


def concatenate(parts) -> dict:
    """The summaries of consecutive chunks of runs as one (``late_samples`` is the same for
    every chunk of one scenario: the first one's)."""
    return {k: (parts[0][k] if k == 'late_samples' else np.concatenate([p[k] for p in parts]))
            for k in parts[0]}
