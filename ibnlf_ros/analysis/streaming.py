"""The metrics of ``ibnlf_ros.core.metrics.compute_metrics`` and a figure envelope, computed
block by block in bounded memory (no I/O).

``StreamingMetrics`` gives exactly the keys and values of ``compute_metrics`` on the
concatenated blocks (sums differ only by rounding, below 1e-12 relative). It holds only the
samples that can still fall in the late window (the last ``window`` seconds), so its memory
grows with the window, never with the run. ``Envelope`` keeps the min and max of each column
per bin of a fixed number of samples, so a figure drawn from it still shows every spike.
``LearningCurve`` follows how learning went: RMS ||z|| over the preceding window at every
1/16 of a window, and ||W_i|| there, in bins whose count grows with the run but stays bounded.
"""

from __future__ import annotations

import numpy as np

from ..core.metrics import DEFAULT_WINDOW, SETTLE_FRACTION

__all__ = ['StreamingMetrics', 'Envelope', 'LearningCurve']


class StreamingMetrics:
    """``compute_metrics`` over blocks fed in time order with ``add``."""

    def __init__(self, kc, window: float = DEFAULT_WINDOW, center=None) -> None:
        self.kc = np.asarray(kc, dtype=float)
        if self.kc.shape != (3,):
            raise ValueError(f'kc must have 3 entries; got {self.kc.tolist()}')
        self.center = np.zeros(3) if center is None else np.asarray(center, dtype=float)
        self.window = float(window)
        self.band = SETTLE_FRACTION * self.kc
        self.n = 0
        self.t_first = self.t_last = None
        self.sum_tau2 = None                      # per joint: sized by the first block
        self.peak_tau = None
        self.max_ratio = np.full(3, -np.inf)
        self.min_margin = np.full(3, np.inf)
        self.violations = 0
        self.max_wn = np.full(3, -np.inf)
        self.first_wn = self.last_wn = None
        self.finite_wn = True
        self.before_max = np.full(3, -np.inf)     # weight norms of samples out of the window
        self.n_before = 0
        self.settle: list = [None, None, None]
        self.pending = [False, False, False]      # the last sample seen was outside the band
        self._tail: list[tuple] = []              # blocks (t, z, wn) that may be in the window

    def add(self, t, x, x_ref, tau, wn) -> None:
        t = np.asarray(t, dtype=float)
        if t.size == 0:
            return
        x, x_ref = np.asarray(x, dtype=float), np.asarray(x_ref, dtype=float)
        tau, wn = np.asarray(tau, dtype=float), np.asarray(wn, dtype=float)
        z = x - x_ref
        absz = np.abs(z)
        ratio = (np.abs(x - self.center) if np.any(self.center) else np.abs(x)) / self.kc
        if self.sum_tau2 is None:
            self.sum_tau2 = np.zeros(tau.shape[1])
            self.peak_tau = np.full(tau.shape[1], -np.inf)
        if self.n == 0:
            self.t_first = float(t[0])
            self.first_wn = wn[0].copy()
            self.settle = [self.t_first] * 3
        self.n += t.size
        self.t_last = float(t[-1])
        self.sum_tau2 += np.sum(tau ** 2, axis=0)
        self.peak_tau = np.maximum(self.peak_tau, np.max(np.abs(tau), axis=0))
        self.max_ratio = np.maximum(self.max_ratio, np.max(ratio, axis=0))
        self.min_margin = np.minimum(self.min_margin, np.min(1.0 - ratio, axis=0))
        self.violations += int(np.count_nonzero(np.any(ratio >= 1.0, axis=1)))
        self.max_wn = np.maximum(self.max_wn, np.max(wn, axis=0))
        self.finite_wn = self.finite_wn and bool(np.all(np.isfinite(wn)))
        self.last_wn = wn[-1].copy()
        outside = absz > self.band
        for i in range(3):
            idx = np.flatnonzero(outside[:, i])
            if idx.size:
                j = int(idx[-1])
                if j == t.size - 1:
                    self.pending[i] = True
                    self.settle[i] = None
                else:
                    self.pending[i] = False
                    self.settle[i] = float(t[j + 1])
            elif self.pending[i]:
                self.pending[i] = False
                self.settle[i] = float(t[0])
        self._tail.append((t, z, wn))
        # blocks that lie wholly before the window can never be in it again: fold them
        horizon = self.t_last - self.window
        while self._tail and self._tail[0][0][-1] < horizon:
            _, _, w = self._tail.pop(0)
            self.before_max = np.maximum(self.before_max, np.max(w, axis=0))
            self.n_before += w.shape[0]

    def result(self, scenario: str = '', extra: dict | None = None) -> dict:
        """The dict of ``compute_metrics`` for everything added."""
        if self.n == 0:
            raise ValueError('no samples to compute metrics from: expected at least one')
        t = np.concatenate([b[0] for b in self._tail])
        z = np.concatenate([b[1] for b in self._tail])
        wn = np.concatenate([b[2] for b in self._tail])
        t0 = max(self.t_last - self.window, self.t_first)
        late = t >= t0
        before_max = self.before_max
        if np.any(~late):
            before_max = np.maximum(before_max, np.max(wn[~late], axis=0))
        if self.n_before == 0 and not np.any(~late):
            before_max = self.first_wn
        late_max = np.max(wn[late], axis=0)
        bounded = bool(self.finite_wn and np.all(late_max <= 1.5 * before_max + 1e-6))
        zl = z[late]
        m = {
            'scenario': scenario,
            'duration': float(self.t_last - self.t_first),
            'window': [t0, self.t_last],
            'rms_z': np.sqrt(np.mean(zl ** 2, axis=0)).tolist(),
            'max_abs_z': np.max(np.abs(zl), axis=0).tolist(),
            'max_abs_x_over_kc': self.max_ratio.tolist(),
            'min_barrier_margin': self.min_margin.tolist(),
            'peak_tau': self.peak_tau.tolist(),
            'rms_tau': np.sqrt(self.sum_tau2 / self.n).tolist(),
            'final_weight_norms': self.last_wn.tolist(),
            'violations': self.violations,
            'settling_time': list(self.settle),
            'samples': int(self.n),
            'kc': self.kc.tolist(),
            **({'box_center': self.center.tolist()} if np.any(self.center) else {}),
            'rms_z_total': float(np.sqrt(np.mean(np.sum(zl ** 2, axis=1)))),
            'max_weight_norms': self.max_wn.tolist(),
            'weights_bounded': bounded,
        }
        if extra:
            m.update(extra)
        return m


class Envelope:
    """Min and max of each column per bin of ``bin_size`` samples, for drawing."""

    def __init__(self, bin_size: int, columns: int) -> None:
        self.b = max(int(bin_size), 1)
        self.cols = columns
        self._ct = np.zeros(0)
        self._cv = np.zeros((0, columns))
        self._t: list = []
        self._lo: list = []
        self._hi: list = []

    def add(self, t, v) -> None:
        t = np.concatenate([self._ct, np.asarray(t, dtype=float)])
        v = np.concatenate([self._cv, np.asarray(v, dtype=float)])
        nfull = t.size // self.b
        k = nfull * self.b
        if nfull:
            tt = t[:k].reshape(nfull, self.b)
            vv = v[:k].reshape(nfull, self.b, self.cols)
            self._t.append(np.stack([tt[:, 0], tt[:, -1]], axis=1))
            self._lo.append(vv.min(axis=1))
            self._hi.append(vv.max(axis=1))
        self._ct, self._cv = t[k:].copy(), v[k:].copy()

    def series(self) -> tuple[np.ndarray, np.ndarray]:
        """(t, v): two points per bin, (first t, min) then (last t, max); every sample when
        a bin holds one."""
        ts, lo, hi = list(self._t), list(self._lo), list(self._hi)
        if self._ct.size:
            ts.append(np.array([[self._ct[0], self._ct[-1]]]))
            lo.append(self._cv.min(axis=0, keepdims=True))
            hi.append(self._cv.max(axis=0, keepdims=True))
        if not ts:
            return np.zeros(0), np.zeros((0, self.cols))
        t = np.concatenate(ts)
        lo, hi = np.concatenate(lo), np.concatenate(hi)
        if self.b == 1:
            return t[:, 0], lo
        return t.reshape(-1), np.stack([lo, hi], axis=1).reshape(-1, self.cols)


class LearningCurve:
    """The late RMS ||z|| over time and the weight norms, from blocks fed in time order.

    Time (from the first sample) is cut into bins of ``window / PER_WINDOW`` s; each bin keeps
    the sum of ||z||^2, its sample count, and the time and ||W_i|| of its last sample. At the
    end of every bin the curve gives the RMS ||z|| over the last ``PER_WINDOW`` bins (one
    window), which is the late RMS the run would have had if it had stopped there. A run longer
    than ``MAX_BINS`` bins merges pairs of bins (the bin doubles, a window spans half as many
    bins, down to one), so the memory stays bounded whatever the run's length.
    """

    PER_WINDOW = 16
    MAX_BINS = 1 << 17

    def __init__(self, window: float) -> None:
        self.window = float(window)
        self.per = self.PER_WINDOW
        self.bin = self.window / self.per
        self.t0: float | None = None
        self.sum = np.zeros(0)
        self.n = np.zeros(0, dtype=np.int64)
        self.t_last = np.full(0, np.nan)
        self.wn = np.full((0, 3), np.nan)

    def _grow(self, size: int) -> None:
        if size <= self.sum.size:
            return
        extra = max(size, 2 * self.sum.size) - self.sum.size
        self.sum = np.r_[self.sum, np.zeros(extra)]
        self.n = np.r_[self.n, np.zeros(extra, dtype=np.int64)]
        self.t_last = np.r_[self.t_last, np.full(extra, np.nan)]
        self.wn = np.vstack([self.wn, np.full((extra, 3), np.nan)])

    def _merge(self) -> None:
        """Pairs of bins into one: the bin doubles."""
        m = self.sum.size + self.sum.size % 2
        self._grow(m)
        self.sum = self.sum[0::2] + self.sum[1::2]
        self.n = self.n[0::2] + self.n[1::2]
        later = ~np.isnan(self.t_last[1::2])
        self.t_last = np.where(later, self.t_last[1::2], self.t_last[0::2])
        self.wn = np.where(later[:, None], self.wn[1::2], self.wn[0::2])
        self.bin *= 2.0
        self.per = max(1, self.per // 2)

    def add(self, t, z, wn) -> None:
        t = np.asarray(t, dtype=float)
        if t.size == 0:
            return
        if self.t0 is None:
            self.t0 = float(t[0])
        while (t[-1] - self.t0) / self.bin >= self.MAX_BINS:
            self._merge()
        k = np.floor((t - self.t0) / self.bin).astype(np.int64)
        size = int(k[-1]) + 1
        self._grow(size)
        zz = np.sum(np.square(np.asarray(z, dtype=float)), axis=1)
        self.sum[:size] += np.bincount(k, weights=zz, minlength=size)
        self.n[:size] += np.bincount(k, minlength=size)
        last = np.flatnonzero(np.r_[k[1:] != k[:-1], True])      # each bin's last sample
        self.t_last[k[last]] = t[last]
        self.wn[k[last]] = np.asarray(wn, dtype=float)[last]

    def _used(self) -> int:
        return int(np.flatnonzero(self.n)[-1]) + 1 if np.any(self.n) else 0

    def curve(self) -> dict:
        """At the end of every bin with samples: t [s from the first sample], the RMS ||z||
        over the window that ends there (``rms_z``; shorter at the start), ||W_i||."""
        used = self._used()
        cs = np.r_[0.0, np.cumsum(self.sum[:used])]
        cn = np.r_[0, np.cumsum(self.n[:used])]
        e = np.arange(1, used + 1)
        b = np.maximum(e - self.per, 0)
        keep = self.n[:used] > 0
        rms = np.sqrt((cs[e] - cs[b]) / np.maximum(cn[e] - cn[b], 1))
        return {'t': (self.t_last[:used] - self.t0)[keep], 'rms_z': rms[keep],
                'weight_norms': self.wn[:used][keep], 'window': self.window, 'bin': self.bin}

    def summary(self) -> dict:
        """Consecutive windows from the first sample, the last one taking a remainder shorter
        than half a window (a run of 20.000 s gives [0, 4), ..., [16, 20]: the last is the late
        window of the metrics): their ends [s from the first sample], RMS ||z||, ||W_i|| there.
        """
        used = self._used()
        edges = list(range(0, used, self.per)) + [used]
        if len(edges) > 2 and edges[-1] - edges[-2] < self.per / 2:
            del edges[-2]
        ends, rms, wns = [], [], []
        for b, e in zip(edges[:-1], edges[1:]):
            n = int(np.sum(self.n[b:e]))
            if n:
                j = b + int(np.flatnonzero(self.n[b:e])[-1])
                ends.append(float(self.t_last[j] - self.t0))
                rms.append(float(np.sqrt(np.sum(self.sum[b:e]) / n)))
                wns.append(self.wn[j].tolist())
        return {'window': self.window, 'bin': self.bin, 't_end': ends, 'rms_z': rms,
                'weight_norms': wns}
