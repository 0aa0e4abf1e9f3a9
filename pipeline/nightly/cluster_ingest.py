"""The nightly ingest's parallel half: new GPS files parsed and CAN logs decoded ahead of the writer.

The single DuckDB writer ingests vehicle after vehicle (one transaction per vehicle and kind,
:mod:`pipeline.ingest.gps.batch`, :mod:`pipeline.ingest.can.batch`). Parsing and decoding are
pure per-file work, done by two kinds of hands:

- the cluster's workers take files in the order the writer will consume them, a few at a time
  (each finished file lets the next one in), so while the writer writes vehicle k they already
  parse vehicle k+1 and beyond;
- the writer itself, when it needs a vehicle whose files are not all done, parses the ones no
  worker has taken yet, from the last one backwards, until it meets the workers; then it waits
  only for the few files they hold.

So with a local cluster of N processes, the writer is one of the N: the read-ahead uses N-1 of
the workers (the writer is the N-th), and N CPU-bound processes, not N+1, share the machine
while the inbox is parsed. With an existing scheduler (``--scheduler``) every one of its
workers takes files, and the writer helps as well. The writer's help is off by default
(:data:`WRITER_HELPS`, measured): then all N workers take files, up to
:data:`PARSE_AHEAD_FILES` ahead, and the writer only writes. Each file is parsed exactly once, by the
same function wherever it runs, and written in the same order, so the tables do not depend
on who parsed what.
"""

from __future__ import annotations

import threading
import time

from pipeline.ingest.can.batch import decode_task
from pipeline.ingest.gps.batch import parse_gps_task
from pipeline.ingest.gps.fixes import MAX_SPEED_MPS

#: Files parsed / decoded ahead of the writer (their frames wait in worker memory until written).
PARSE_AHEAD_FILES = 400
#: Files a worker holds at a time when the writer helps (one running, the next one queued behind
#: it); the writer takes everything else that it reaches first.
PER_WORKER = 2
#: Whether the nightly's writer parses files itself (see the module docstring). Off: measured on
#: the 20-vehicle x 90-day fleet with 2 workers on a loaded 2-core machine (load 12-16), the
#: writer parsed most files itself and the nightly took 1906 s against 1077 s serially. Its
#: pure-Python parsing holds the GIL that its own Dask client thread needs to hand the worker
#: its next file, so the worker starved. With it off, every local worker takes files, up to
#: :data:`PARSE_AHEAD_FILES` ahead, and the writer only writes.
WRITER_HELPS = False


def _task(item: tuple):
    """The parse of one queued file: ``(function, *args)`` (the same on a worker or in the writer)."""
    kind, v, f, sha = item
    if kind == "gps":
        return parse_gps_task, (str(f), sha), v.vehicle_id, None, None, None, MAX_SPEED_MPS
    return decode_task, str(f), str(v.dbc), str(v.signals) if v.signals else None


class Ahead:
    """Every vehicle's new GPS files and CAN logs, parsed by the cluster and by the writer.

    Parameters
    ----------
    cluster : pipeline.dask_pool.SharedCluster
        Serial (no cluster): nothing is submitted and the stages parse in process.
    todo : list of (vehicle, kind, [(path, sha256), ...])
        In the order the writer ingests them.
    writer_helps : bool, optional
        The writer parses the files of the vehicle it needs that no worker took yet (default
        :data:`WRITER_HELPS`).
    per_worker : int, optional
        Files a worker holds at a time (default :data:`PER_WORKER`; 0: the cluster takes none).

    Attributes
    ----------
    parsed_here, parsed_on_cluster : int
        How many files the writer and the workers parsed (reported in the nightly's summary).
    seconds_here : float
        The writer's seconds spent parsing (the rest of :meth:`take` is waiting for workers).
    """

    def __init__(self, cluster, todo: list, writer_helps: bool | None = None, per_worker: int | None = None):
        writer_helps = WRITER_HELPS if writer_helps is None else writer_helps
        self.queue = []
        if cluster.scheduler is not None or cluster.workers > 1:
            self.queue = [(kind, v, f, sha) for v, kind, new in todo if kind == "gps" or (kind == "can" and v.dbc)
                          for f, sha in new]
        self.index = {(kind, sha): i for i, (kind, _, _, sha) in enumerate(self.queue)}
        self.claimed = [False] * len(self.queue)
        self.cluster, self.writer_helps, self.futures = cluster, writer_helps, {}
        self.pos, self.running = 0, 0
        self.parsed_here = self.parsed_on_cluster = 0
        self.seconds_here = 0.0
        self._lock = threading.RLock()
        self._client, self._where, self._limit = None, None, 0
        if self.queue:
            self._client = cluster.client()
            workers = sorted(self._client.scheduler_info()["workers"])
            if cluster.scheduler is None and writer_helps:
                workers = workers[:max(1, cluster.workers - 1)]  # the writer is the N-th process
                self._where = workers
            self._limit = (len(workers) * (PER_WORKER if per_worker is None else per_worker) if writer_helps
                           else PARSE_AHEAD_FILES)
        self._fill()

    def _fill(self) -> None:
        """Let the workers take the next unclaimed files, up to their share and the memory window."""
        with self._lock:
            while (self.pos < len(self.queue) and self.running < self._limit
                   and len(self.futures) < PARSE_AHEAD_FILES):
                i = self.pos
                self.pos += 1
                if self.claimed[i]:
                    continue  # the writer parsed it
                self.claimed[i] = True
                fn, *args = _task(self.queue[i])
                fut = self._client.submit(fn, *args, pure=False, workers=self._where)
                kind, _, _, sha = self.queue[i]
                self.futures[(kind, sha)] = fut
                self.running += 1
                self.parsed_on_cluster += 1
                fut.add_done_callback(self._done)  # runs in the client's callback thread

    def _done(self, _fut) -> None:
        with self._lock:
            self.running -= 1
        self._fill()

    def _claim(self, key) -> bool:
        """Claim one queued file for the writer (False: a worker has it already)."""
        with self._lock:
            i = self.index.get(key)
            if i is None or self.claimed[i]:
                return False
            self.claimed[i] = True
            return True

    def take(self, kind: str, new: list) -> dict:
        """sha256 -> parse result of one vehicle's new files of ``kind`` (every one of them).

        The writer first parses, from the last file backwards, those no worker has taken, then
        waits for the workers' ones; the workers meanwhile go on with the next vehicles.
        """
        out: dict = {}
        if not self.queue:
            return out
        if self.writer_helps:
            t0 = time.perf_counter()
            for _, sha in reversed(new):
                if not self._claim((kind, sha)):
                    break  # the workers took every file before this one
                fn, *args = _task(self.queue[self.index[(kind, sha)]])
                out[sha] = fn(*args)
                with self._lock:
                    self.parsed_here += 1
            self.seconds_here += time.perf_counter() - t0
        with self._lock:
            futs = {sha: self.futures.pop((kind, sha)) for _, sha in new if (kind, sha) in self.futures}
        self._fill()
        if futs:
            out.update(zip(futs, self._client.gather(list(futs.values()))))
        return out
