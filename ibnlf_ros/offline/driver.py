"""The one driver of the offline studies: drawn runs simulated in chunks, and their outputs.

``RunSettings`` says how a set of drawn runs (``draws``: q0, payload and, when disturbed, d,
t_on, t_off) is simulated: runs per chunk, the law, whether the draws' disturbances act,
how each chunk's noise is seeded, what is recorded, the engine and the faults. ``study`` runs
it per law and chunk (resumable, and on Dask), ``safety`` with faults and a load sweep,
``montecarlo`` with the scenario's own disturbance, recording every series; see
``STUDY``, ``SAFETY`` and ``MONTECARLO``. ``simulate_chunk`` simulates one chunk,
``run_chunks`` them all in turn. The helpers below them are the command-line options and
output files the studies share.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ibnlf_ros.scenario import Scenario, load_scenario
from sim_plant.config import PlantConfig

from .draws import DEFAULT_LIMIT, is_rrp, step_disturbance
from .simulate import simulate_batch

__all__ = ['RunSettings', 'STUDY', 'SAFETY', 'MONTECARLO', 'NOISE_SEED_STRIDE',
           'simulate_chunk', 'run_chunks', 'robot_steps', 'add_limit_argument',
           'add_noise_argument', 'default_limit', 'command_line', 'parser', 'pyplot',
           'save_figure', 'write_json', 'write_csv']

NOISE_SEED_STRIDE = 1_000_003     # chunk i of seed s: noise seed s * stride + i (study)


@dataclass(frozen=True)
class RunSettings:
    """How a set of drawn runs is simulated, chunk by chunk."""
    chunk: int | None = None      # runs simulated together; None: all at once
    law: str = 'iblf'
    disturb: bool = True          # the draws' d while t_on <= t < t_off replaces the
    #                               scenario's disturbance; False keeps the scenario's
    noise_seed: int | None = None  # chunk i's noise seed: noise_seed NOISE_SEED_STRIDE + i;
    #                                None: the scenario's, the same for every chunk
    record: bool = False          # keep every series (the log's (K, N, ...) arrays)
    track_first: bool = False     # keep x and x_ref of run 0 of chunk 0 (summary track_x)
    timing: bool = False          # keep the wall time of each control step
    freeze_diverged: bool = True  # hold a diverging run and flag it instead of raising
    compiled: bool = False        # the compiled C engine (iblf on the RRP arm)
    drop_every: int = 0           # faults: lose every n-th state
    delay_steps: int = 0          # ... and delay the state by this many samples

    def chunks(self, runs: int) -> int:
        """How many chunks ``runs`` runs take."""
        return 1 if self.chunk is None else math.ceil(runs / self.chunk)

    def runs_of(self, index: int, runs: int) -> slice:
        """The runs of chunk ``index`` of ``runs``."""
        if self.chunk is None:
            return slice(0, runs)
        return slice(index * self.chunk, min((index + 1) * self.chunk, runs))


# the settings of each study (``study`` adds the law, chunk, seed and engine of its spec;
# ``safety`` its batch and faults)
STUDY = RunSettings(track_first=True, timing=True)
SAFETY = RunSettings(chunk=250)
MONTECARLO = RunSettings(disturb=False, record=True, freeze_diverged=False)


def simulate_chunk(sc: Scenario, draws: dict, settings: RunSettings, index: int = 0,
                   progress=None) -> dict:
    """The log of ``simulate_batch`` (or of the compiled engine) for chunk ``index`` of the
    drawn runs, started at rest."""
    sl = settings.runs_of(index, len(draws['payload']))
    if settings.noise_seed is not None:
        plant = dict(sc.plant, noise_seed=int(settings.noise_seed) * NOISE_SEED_STRIDE + index)
        sc = dataclasses.replace(sc, plant=plant)     # keeps a per-run reference suite
    q0 = draws['q0'][sl]
    dist = ((draws['d'][sl], draws['t_on'][sl], draws['t_off'][sl]) if settings.disturb
            else None)
    common = dict(progress=progress, record=settings.record, law=settings.law,
                  track=0 if settings.track_first and index == 0 else None,
                  timing=settings.timing, freeze_diverged=settings.freeze_diverged,
                  drop_every=settings.drop_every, delay_steps=settings.delay_steps)
    if settings.compiled:
        from .engine.batch import simulate_batch_fast
        return simulate_batch_fast(sc, q0, np.zeros_like(q0), draws['payload'][sl],
                                   step_disturbance=dist, engine='c', **common)
    return simulate_batch(sc, q0, np.zeros_like(q0), draws['payload'][sl],
                          disturbance=None if dist is None else step_disturbance(*dist),
                          **common)


def run_chunks(sc: Scenario, draws: dict, settings: RunSettings, label: str = '',
               progress=None) -> list:
    """The logs of every chunk of the drawn runs, in order. ``progress(label)`` gives the
    progress callback of a chunk, labelled '``label`` runs a-b of n'."""
    n = len(draws['payload'])
    logs = []
    for i in range(settings.chunks(n)):
        sl = settings.runs_of(i, n)
        cb = progress(f'{label} runs {sl.start + 1}-{sl.stop} of {n}') if progress else None
        logs.append(simulate_chunk(sc, draws, settings, i, cb))
    return logs


def robot_steps(sc: Scenario, runs: int) -> int:
    """Control steps of ``runs`` runs of ``sc`` (for robot_steps_per_second)."""
    return runs * (round(sc.duration / PlantConfig(sc.plant).dt) + 1)


def parser(prog: str, doc: str) -> argparse.ArgumentParser:
    """A study's command line: described by its module docstring's first paragraph, the
    scenario first."""
    ap = argparse.ArgumentParser(prog=prog, description=doc.split('\n\n')[0])
    ap.add_argument('scenario', help='paper, tuned, or a path to a scenario YAML')
    return ap


def add_limit_argument(ap, example: str = '') -> None:
    """--limit, as safety and study take it (``example``: appended to the URDF remark)."""
    ap.add_argument('--limit', type=float, default=None,
                    help='effort limit on every joint, controller and plant (default 100 for '
                         f'the RRP arm; a URDF model keeps its own{example})')


def add_noise_argument(ap) -> None:
    ap.add_argument('--noise', type=float, nargs=2, default=[1e-4, 1e-3],
                    metavar=('Q_STD', 'DQ_STD'), help='measurement noise (1e-4 1e-3)')


def default_limit(limit: float | None, sc: Scenario | str) -> float | None:
    """--limit as given, else ``DEFAULT_LIMIT`` for the RRP arm (a URDF model keeps its own);
    ``sc`` a scenario or its name (loaded only when ``limit`` is None)."""
    if limit is not None:
        return limit
    return DEFAULT_LIMIT if is_rrp(load_scenario(sc) if isinstance(sc, str) else sc) else None


def command_line(prog: str, argv=None) -> str:
    """The command as typed (summary.json's ``command``)."""
    return prog + ' ' + ' '.join(sys.argv[1:] if argv is None else argv)


def write_json(path: Path, data: dict) -> None:
    Path(path).write_text(json.dumps(data, indent=2) + '\n')


def write_csv(path: Path, header, rows) -> None:
    with open(path, 'w', newline='') as fh:
        w = csv.writer(fh)
        w.writerow(header)
        w.writerows(rows)


def pyplot():
    """matplotlib.pyplot on the Agg backend (no display)."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    return plt


def save_figure(fig, path: Path, dpi: int) -> None:
    """Lay out, write and close a figure."""
    import matplotlib.pyplot as plt
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
