"""Progress lines of the offline runs on a stream (stderr), refreshed about once a second.

``sim_time_printer`` (simulate, montecarlo): the sim time of one batch. ``ProgressBar``
(study): chunks done of all, and the sim time within the running chunk. ``ChunkBar``
(safety): a bar over the sim time of each labelled chunk.
"""

from __future__ import annotations

import time

__all__ = ['sim_time_printer', 'ProgressBar', 'ChunkBar', 'bar']


def bar(frac: float, width: int = 30) -> str:
    """``[####....]`` filled to ``frac`` (0..1) of ``width``."""
    filled = int(width * frac)
    return f'[{"#" * filled}{"." * (width - filled)}]'


def sim_time_printer(stream, total_s: float):
    """A progress callback cb(t): '  sim time t / total s (p %)', a newline at the end."""
    last = [time.monotonic()]

    def cb(t: float) -> None:
        now = time.monotonic()
        if now - last[0] >= 1.0 or t >= total_s:
            last[0] = now
            stream.write(f'\r  sim time {t:7.3f} / {total_s:.3f} s ({100 * t / total_s:5.1f} %)')
            if t >= total_s:
                stream.write('\n')
            stream.flush()
    return cb


class ProgressBar:
    """One line per study: chunks done of all, and sim time within the running chunk."""

    def __init__(self, stream, total_chunks: int, duration: float) -> None:
        self.stream, self.total, self.duration = stream, total_chunks, duration
        self.done, self.last, self.label = 0, 0.0, ''

    def chunk(self, label: str):
        self.label = label

        def cb(t: float) -> None:
            now = time.monotonic()
            if now - self.last >= 1.0 or t >= self.duration:
                self.last = now
                self.draw(t / self.duration)
        return cb

    def draw(self, frac_in_chunk: float = 0.0) -> None:
        frac = min((self.done + frac_in_chunk) / self.total, 1.0)
        self.stream.write(f'\r  {bar(frac)} {100 * frac:5.1f} % '
                          f'chunk {min(self.done + 1, self.total)}/{self.total} {self.label:24}')
        self.stream.flush()

    def finish_chunk(self) -> None:
        self.done += 1
        self.draw()
        if self.done == self.total:
            self.stream.write('\n')
            self.stream.flush()


class ChunkBar:
    """A progress printer per chunk: ``bar(label)`` is the callback cb(t) of one chunk, a bar
    over its sim time up to ``total`` [s] (set it before each set of runs of another length),
    ending in a newline."""

    def __init__(self, stream, total: float = 1.0) -> None:
        self.stream, self.total = stream, total

    def __call__(self, label: str):
        last = [0.0]

        def cb(t: float) -> None:
            now = time.monotonic()
            if now - last[0] < 1.0 and t < self.total:
                return
            last[0] = now
            frac = min(t / self.total, 1.0)
            self.stream.write(f'\r  {label}: {bar(frac)} {100 * frac:5.1f} %')
            if frac >= 1.0:
                self.stream.write('\n')
            self.stream.flush()
        return cb
