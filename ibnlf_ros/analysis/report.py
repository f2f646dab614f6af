"""Reports: the four-panel figure of the paper's Fig. 1, the learning figure, the metrics file
and the tables.

I/O only; the numbers come from ``ibnlf_ros.core.metrics``.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

__all__ = ['envelope_series', 'write_figure', 'write_learning_figure', 'write_metrics',
           'format_table', 'format_comparison', 'format_learning']

AXES = ('x1', 'x2', 'x3')
MAX_POINTS = 20_000


def write_metrics(path: Path, metrics: Mapping | Sequence[Mapping]) -> Path:
    path = Path(path)
    path.write_text(json.dumps(metrics, indent=2, allow_nan=False) + '\n')
    return path


def _fmt(v):
    if v is None:
        return '-'
    if isinstance(v, float):
        return f'{v:.4g}'
    return str(v)


_ROWS = (('rms_z', 'RMS z (window) [m]'), ('max_abs_z', 'max |z| (window) [m]'),
         ('max_abs_x_over_kc', 'max |x|/kc'), ('min_barrier_margin', 'min barrier margin'),
         ('peak_tau', 'peak tau'), ('rms_tau', 'RMS tau'),
         ('final_weight_norms', 'final |W_i|'), ('settling_time', 'settling time [s]'))


def format_table(m: Mapping) -> str:
    w = m.get('window', [0, 0])
    lines = [f"scenario {m.get('scenario', '')}: {m.get('duration', 0):.3f} s, window "
             f"[{w[0]:.3f}, {w[1]:.3f}] s, violations {m.get('violations')}, weights bounded "
             f"{m.get('weights_bounded')}",
             f"{'metric':<24}{'axis 1':>12}{'axis 2':>12}{'axis 3':>12}"]
    for key, label in _ROWS:
        vals = m.get(key, [None] * 3)
        lines.append(f'{label:<24}' + ''.join(f'{_fmt(v):>12}' for v in vals))
    return '\n'.join(lines)


def format_learning(m: Mapping, most: int = 8) -> str:
    """One line: the late RMS ||z|| of consecutive windows counted back from the end (at most
    ``most``, the first and the last ones), and the weight norms at the end."""
    lg = m.get('learning')
    if not lg or not lg.get('rms_z'):
        return f"learning {m.get('label', '')}: no samples"
    r = lg['rms_z']
    shown = [f'{v:.2g}' for v in r]
    if len(shown) > most:
        shown = shown[:most // 2] + ['...'] + shown[-(most // 2):]
    wn = ', '.join(f'{v:.4g}' for v in lg['weight_norms'][-1])
    gain = f' (first / last {r[0] / r[-1]:.3g}x)' if r[-1] > 0 and len(r) > 1 else ''
    return (f"learning {m.get('label', '')}: RMS |z| of each {lg['window']:g} s window, from "
            f"the start [m]: {', '.join(shown)}{gain}; final |W_i| {wn}")


def format_comparison(items: Sequence[Mapping]) -> str:
    """Side-by-side table of several runs or gain segments: one column per run."""
    labels = [str(m.get('label', m.get('scenario', f'run {i}'))) for i, m in enumerate(items)]
    width = max(14, *(len(s) + 2 for s in labels))
    head = f"{'metric':<30}" + ''.join(f'{s:>{width}}' for s in labels)
    lines = [head]
    if any(m.get('law') for m in items):         # which control law each bag ran
        lines.append(f"{'law':<30}" + ''.join(f"{str(m.get('law', '?')):>{width}}"
                                              for m in items))
    for key, label in _ROWS + (('violations', 'violations'),):
        for ax in range(3):
            vals = []
            for m in items:
                v = m.get(key)
                vals.append(v[ax] if isinstance(v, list) else (v if ax == 0 else ''))
            if key == 'violations' and ax > 0:
                continue
            name = label if key == 'violations' else f'{label} {ax + 1}'
            lines.append(f'{name:<30}' + ''.join(f'{_fmt(v):>{width}}' for v in vals))
    return '\n'.join(lines)


def envelope_series(run: Mapping, bins: int) -> dict:
    """A run's series reduced to two points per bin, (first t, min) and (last t, max), when
    it has more than 2 * bins samples (``envelope`` set); unchanged otherwise."""
    t = np.asarray(run['t'])
    if t.size <= 2 * bins:
        return dict(run)
    b = int(np.ceil(t.size / bins))
    n = t.size // b * b
    out = dict(run)

    def reduce(v):
        v = np.asarray(v, dtype=float)
        full = v[:n].reshape(n // b, b, *v.shape[1:])
        lo, hi = full.min(axis=1), full.max(axis=1)
        if n < v.shape[0]:
            lo = np.concatenate([lo, v[n:].min(axis=0, keepdims=True)])
            hi = np.concatenate([hi, v[n:].max(axis=0, keepdims=True)])
        return np.stack([lo, hi], axis=1).reshape(-1, *v.shape[1:])

    tt = t[:n].reshape(n // b, b)
    ends = np.stack([tt[:, 0], tt[:, -1]], axis=1)
    if n < t.size:
        ends = np.concatenate([ends, [[t[n], t[-1]]]])
    out['t'] = ends.reshape(-1)
    for k in ('x', 'x_ref', 'z', 'tau', 'weight_norms'):
        if k in run:
            out[k] = reduce(run[k])
    out['envelope'] = True
    return out


def _line(ax, t, v, envelope: bool, **kw) -> None:
    """A series, or its min/max envelope (pairs of points per bin) as a band whose edges are
    the min and the max: every spike shows, and a dense signal stays cheap to draw."""
    if not envelope:
        ax.plot(t, v, **kw)
        return
    tb, lo, hi = t[0::2], v[0::2], v[1::2]
    ax.fill_between(tb, lo, hi, color=kw.get('color'), alpha=0.35, linewidth=0)
    ax.plot(np.r_[tb, np.nan, tb], np.r_[lo, np.nan, hi], **kw)


def write_figure(path: Path, runs: Sequence[Mapping], title: str = '') -> Path:
    """Fig. 1 of the paper: (a) x, x_d and +-kc; (b) z; (c) tau; (d) |W_i|. Runs overlay."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(4, 3, figsize=(13, 10), sharex=True)
    colors = plt.rcParams['axes.prop_cycle'].by_key()['color']
    for r, run in enumerate(runs):
        # a long run is drawn from a min/max envelope of at most MAX_POINTS points a line:
        # the panels are an overview that still shows every spike; the metrics use every
        # sample
        if not run.get('envelope'):
            run = envelope_series(run, MAX_POINTS // 2)
        t = np.asarray(run['t'])
        c = colors[r % len(colors)]
        lab = run.get('label', '')
        ls = '-' if r == 0 else '--'
        env = bool(run.get('envelope'))
        tau = np.asarray(run['tau'])
        center = np.zeros(3) if run.get('box_center') is None else \
            np.asarray(run['box_center'], dtype=float)
        # n joints over the three (c) panels: joint j in panel j for n = 3, else in chunks
        groups = np.array_split(np.arange(tau.shape[1]), 3)
        tau_titles = [', '.join(f'tau_{j + 1}' for j in g) for g in groups]
        for i in range(3):
            _line(axs[0, i], t, run['x'][:, i], env, color=c, ls=ls, lw=1.2,
                  label=f'x {lab}'.strip())
            if r == 0:
                _line(axs[0, i], t, run['x_ref'][:, i], env, color='k', lw=0.8, ls=':',
                      label='x_d')
                kc = run['kc'][i]
                for s in (1, -1):
                    axs[0, i].axhline(center[i] + s * kc, color='r', lw=0.8)
            _line(axs[1, i], t, run['z'][:, i], env, color=c, ls=ls, lw=1.0, label=lab)
            for k, j in enumerate(groups[i]):
                cj = c if tau.shape[1] == 3 else colors[(r + k) % len(colors)]
                _line(axs[2, i], t, tau[:, j], env, color=cj, ls=ls, lw=0.8,
                      label=f'tau_{j + 1} {lab}'.strip() if tau.shape[1] != 3 else lab)
            if tau.shape[1] != 3 and r == 0:
                axs[2, i].legend(fontsize=7, loc='best')
            _line(axs[3, i], t, run['weight_norms'][:, i], env, color=c, ls=ls, lw=1.0,
                  label=lab)
    centred = any(run.get('box_center') is not None and np.any(run['box_center'])
                  for run in runs)
    names = ('(a) x_%d, x_d%d, c_%d +-kc_%d [m]' if centred else '(a) x_%d, x_d%d, +-kc_%d [m]',
             '(b) z_%d [m]', '(c) tau_%d', '(d) |W_%d|')
    for row, fmt in enumerate(names):
        for i in range(3):
            n = fmt.count('%d')
            head = f'(c) {tau_titles[i]}' if row == 2 and tau.shape[1] != 3 else \
                fmt % ((i + 1,) * n)
            axs[row, i].set_title(head, fontsize=9)
            axs[row, i].grid(True, lw=0.3)
    axs[0, 0].legend(fontsize=7, loc='best')
    if len(runs) > 1:
        axs[1, 0].legend(fontsize=7, loc='best')
    for i in range(3):
        axs[3, i].set_xlabel('t [s]')
    if title:
        fig.suptitle(title)
    # a fixed layout: tight_layout measured every tick label of the 12 panels and took half
    # of the figure's time (1.3 of 2.8 s on the CI machine); these margins fit the labels
    fig.subplots_adjust(left=0.055, right=0.99, top=0.935 if title else 0.965, bottom=0.05,
                        hspace=0.32, wspace=0.22)
    path = Path(path)
    # zlib level 1: a fifth of the encoding time of the default 6, a file about 10 % larger
    fig.savefig(path, dpi=110, pil_kwargs={'compress_level': 1})
    plt.close(fig)
    return path


def write_learning_figure(path: Path, runs: Sequence[Mapping], title: str = '') -> Path:
    """How learning went, per run: (a) |W_i| over time; (b) the late RMS ||z|| over time (the
    RMS over the window that ends at each time, log scale; dotted while the run is shorter
    than a window), each consecutive window's RMS marked and the last one labelled."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    fig, (aw, az) = plt.subplots(1, 2, figsize=(13, 4.6))
    colors = plt.rcParams['axes.prop_cycle'].by_key()['color']
    styles = ('-', '--', ':')
    window = None
    for r, run in enumerate(runs):
        if not run.get('envelope'):
            run = envelope_series(run, MAX_POINTS // 2)
        c = colors[r % len(colors)]
        lab = run.get('label', '')
        env = bool(run.get('envelope'))
        t = np.asarray(run['t'])
        for i in range(3):          # one run: a colour per axis; several: a colour per run
            one = len(runs) == 1
            _line(aw, t, np.asarray(run['weight_norms'])[:, i], env,
                  color=colors[i] if one else c, ls='-' if one else styles[i], lw=1.1,
                  label=f'|W_{i + 1}|' if one else f'|W_{i + 1}| {lab}'.strip())
        lc = run['learning']
        window = lc['window']
        rms = np.where(lc['rms_z'] > 0, lc['rms_z'], np.nan)
        # dotted while the window reaches back past the start (up to the first whole window)
        short = lc['t'] < window - 0.5 * lc['bin']
        first = int(np.argmin(short)) if not short.all() else short.size - 1
        az.plot(lc['t'][:first + 1], rms[:first + 1], color=c, lw=1.0, ls=':')
        az.plot(lc['t'][first:], rms[first:], color=c, lw=1.2, label=lab or None)
        w = run.get('windows')
        if w and w['rms_z']:
            az.plot(w['t_end'], w['rms_z'], 'o', color=c, ms=4,
                    label=f'each {window:g} s window' if r == 0 else None)
            az.annotate(f'last {window:g} s: {w["rms_z"][-1]:.2g} m',
                        (w['t_end'][-1], w['rms_z'][-1]), xytext=(-8, -6),
                        textcoords='offset points', ha='right', va='top', fontsize=8,
                        color=c)
    aw.set_title('(a) weight norms |W_i|' + ('' if len(runs) == 1 else
                 ' (solid i = 1, dashed 2, dotted 3)'), fontsize=9)
    aw.set_xlabel('t [s]')
    aw.grid(True, lw=0.3)
    aw.legend(fontsize=7, loc='best', ncol=max(1, min(len(runs), 3)))
    az.set_yscale('log')
    az.set_title(f'(b) late RMS ‖z‖ over time: the RMS over the {window:g} s before t [m]',
                 fontsize=9)
    az.set_xlabel('t [s]')
    az.grid(True, which='major', lw=0.3)
    az.legend(fontsize=7, loc='best')
    if title:
        fig.suptitle(title)
    fig.subplots_adjust(left=0.06, right=0.99, top=0.86 if title else 0.92, bottom=0.12,
                        wspace=0.18)
    path = Path(path)
    fig.savefig(path, dpi=110, pil_kwargs={'compress_level': 1})
    plt.close(fig)
    return path
