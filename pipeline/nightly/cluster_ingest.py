"""The nightly ingest's parallel half: new GPS files parsed and CAN logs decoded ahead of the writer.

The single DuckDB writer ingests vehicle after vehicle (one transaction per vehicle and kind,
:mod:`pipeline.ingest.gps.batch`, :mod:`pipeline.ingest.can.batch`). Parsing and decoding are
pure per-file work, done on the cluster's workers in the order the writer will consume the
files, up to :data:`PARSE_AHEAD_FILES` files ahead of it (each file the writer takes lets
the next ones in), so while the writer writes vehicle k the workers parse vehicle k+1 and
beyond. The writer only writes: each file is parsed exactly once, by the same function
wherever it runs, and written in the same order, so the tables do not depend on who parsed what.

A task parses :data:`CHUNK_FILES` consecutive files of one vehicle's delivery, not one file:
a file takes 25-70 ms to parse, and every task costs the process that holds the scheduler
and the client (the writer, for a local cluster) a few milliseconds of its own CPU. Measured
with two workers on 2 cores: 3,000 one-file tasks of 30 ms took the client's process 24.4 CPU
seconds and 61 s of wall time; the same work in 375 tasks of 8 files, 5.7 s and 49 s.
"""

from __future__ import annotations

import threading

from pipeline.ingest.can.batch import decode_task
from pipeline.ingest.gps.batch import parse_gps_task
from pipeline.ingest.gps.fixes import MAX_SPEED_MPS

#: Files parsed / decoded ahead of the writer (their frames wait in worker memory until written).
PARSE_AHEAD_FILES = 400
#: Files of one vehicle's delivery parsed by one task (see the module docstring).
CHUNK_FILES = 8


def _call(kind: str, v, f, sha: str) -> tuple:
    """The parse of one queued file: ``(function, *args)`` (plain values: it is shipped to a worker)."""
    if kind == "gps":
        return parse_gps_task, (str(f), sha), v.vehicle_id, None, None, None, MAX_SPEED_MPS
    return decode_task, str(f), str(v.dbc), str(v.signals) if v.signals else None


def parse_files(calls: list[tuple]) -> list:
    """Run several :func:`_call` parses in one task (on a worker): their results, in order."""
    return [fn(*args) for fn, *args in calls]


class Ahead:
    """Every vehicle's new GPS files and CAN logs, parsed on the cluster ahead of the writer.

    Parameters
    ----------
    cluster : pipeline.dask_pool.SharedCluster
        Serial (no cluster): nothing is submitted and the stages parse in process.
    todo : list of (vehicle, kind, [(path, sha256), ...])
        In the order the writer ingests them.

    Attributes
    ----------
    files_on_cluster, tasks : int
        How many files were parsed on the cluster, in how many tasks (the nightly's summary).
    """

    def __init__(self, cluster, todo: list):
        self.chunks: list[tuple[str, list[str], list[tuple]]] = []  # (kind, shas, calls)
        if not cluster.serial:
            for v, kind, new in todo:
                if kind == "gps" or (kind == "can" and v.dbc):
                    for i in range(0, len(new), CHUNK_FILES):
                        part = new[i:i + CHUNK_FILES]
                        self.chunks.append((kind, [sha for _, sha in part],
                                            [_call(kind, v, f, sha) for f, sha in part]))
        self.where = {(kind, sha): k for k, (kind, shas, _) in enumerate(self.chunks) for sha in shas}
        self.futures: dict = {}  # chunk index -> future, submitted and not yet taken
        self.pos = 0  # the next chunk to submit
        self.files_on_cluster = self.tasks = 0
        self._lock = threading.RLock()
        self._client = cluster.client() if self.chunks else None
        self._fill()

    def _in_flight(self) -> int:
        return sum(len(self.chunks[k][1]) for k in self.futures)

    def _fill(self, upto: int = -1) -> None:
        """Submit the next chunks while the window has room, and at least those up to ``upto``."""
        with self._lock:
            while self.pos < len(self.chunks) and (self.pos <= upto or self._in_flight() < PARSE_AHEAD_FILES):
                k = self.pos
                self.pos += 1
                self.futures[k] = self._client.submit(parse_files, self.chunks[k][2], pure=False)
                self.files_on_cluster += len(self.chunks[k][1])
                self.tasks += 1

    def take(self, kind: str, new: list) -> dict:
        """sha256 -> parse result of one vehicle's new files of ``kind`` (every one of them)."""
        if not self.chunks:
            return {}
        ks = sorted({self.where[(kind, sha)] for _, sha in new if (kind, sha) in self.where})
        if not ks:
            return {}
        self._fill(upto=ks[-1])  # a delivery larger than the window: its last chunks now
        with self._lock:
            futs = [self.futures.pop(k) for k in ks]
        self._fill()  # the files taken free the window for the next vehicles
        out: dict = {}
        for k, res in zip(ks, self._client.gather(futs)):
            out.update(zip(self.chunks[k][1], res))
        return out
