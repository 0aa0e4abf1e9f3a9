"""Where a nightly's wall time goes: seconds per phase of the batch, reported in its summary.

The ``runs`` table only times what happens inside a stage run (the database writes); the rest
of a batch (hashing the inbox, waiting for the workers' parsed files, reading a stage's inputs,
snapshots, starting and stopping the cluster) is timed here, phase by phase, so that the
phases add up to the batch's wall time and ``rest`` (what no phase covers) stays near zero.
"""

from __future__ import annotations

import time
from contextlib import contextmanager


class Phases:
    """Wall seconds per named phase; nested phases are subtracted from their parent.

    ``with phases("match"): ...`` adds the block's seconds to ``match``; a phase opened
    inside another one (``snapshot`` inside ``ingest.write``) counts only for itself, so
    the phases never count a second twice and their sum is the time they cover.
    """

    def __init__(self):
        self.seconds: dict[str, float] = {}
        self._t0 = time.perf_counter()
        self._stack: list[list] = []  # [name, start, seconds spent in nested phases]

    @contextmanager
    def __call__(self, name: str):
        start = time.perf_counter()
        self._stack.append([name, start, 0.0])
        try:
            yield
        finally:
            _, _, inner = self._stack.pop()
            spent = time.perf_counter() - start
            self.seconds[name] = self.seconds.get(name, 0.0) + spent - inner
            if self._stack:
                self._stack[-1][2] += spent

    def add(self, name: str, seconds: float) -> None:
        """Move ``seconds`` measured inside the current phase (by a stage) to phase ``name``."""
        self.seconds[name] = self.seconds.get(name, 0.0) + seconds
        if self._stack:
            self._stack[-1][2] += seconds

    def report(self) -> dict[str, float]:
        """Seconds per phase (rounded), plus ``rest``: the wall time since creation no phase covers."""
        wall = time.perf_counter() - self._t0
        out = {k: round(v, 2) for k, v in self.seconds.items()}
        out["rest"] = round(wall - sum(self.seconds.values()), 2)
        return out
