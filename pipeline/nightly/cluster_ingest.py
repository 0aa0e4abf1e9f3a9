"""The nightly ingest's parallel half: new GPS files parsed and CAN logs decoded ahead on the cluster.

The single DuckDB writer ingests vehicle after vehicle (one transaction per vehicle and kind,
:mod:`pipeline.ingest.gps.batch`, :mod:`pipeline.ingest.can.batch`). Parsing and decoding are
pure per-file work, so they are submitted to the shared cluster in the order the writer will
consume them: while it writes vehicle k, the workers already parse and decode vehicle k+1 and
beyond, and the writer only receives ready frames.
"""

from __future__ import annotations

from pipeline.ingest.can.batch import decode_task
from pipeline.ingest.gps.batch import parse_gps_task
from pipeline.ingest.gps.fixes import MAX_SPEED_MPS

#: Files parsed / decoded ahead of the writer (their frames wait in worker memory until written).
PARSE_AHEAD_FILES = 400


class Ahead:
    """The ingest's parallel half: every vehicle's new GPS files parsed and CAN logs decoded on the
    cluster, submitted in the order the single writer consumes them.

    At most :data:`PARSE_AHEAD_FILES` files are in flight or waiting (their frames sit in worker
    memory until written); each :meth:`take` hands one vehicle's futures to the writer and tops
    the window up, so the workers decode vehicle k+1.. while this process writes vehicle k.
    Serial (no cluster): nothing is submitted and the stages parse and decode in process.
    """

    def __init__(self, cluster, todo: list):
        self.queue = []
        if cluster.scheduler is not None or cluster.workers > 1:
            self.queue = [(kind, v, f, sha) for v, kind, new in todo if kind == "gps" or (kind == "can" and v.dbc)
                          for f, sha in new]
        self.cluster, self.pos, self.futures = cluster, 0, {}
        self._fill()

    def _fill(self) -> None:
        client = self.cluster.client() if self.pos < len(self.queue) else None
        while self.pos < len(self.queue) and len(self.futures) < PARSE_AHEAD_FILES:
            kind, v, f, sha = self.queue[self.pos]
            self.pos += 1
            if kind == "gps":
                fut = client.submit(parse_gps_task, (str(f), sha), v.vehicle_id, None, None, None, MAX_SPEED_MPS,
                                    pure=False)
            else:
                fut = client.submit(decode_task, str(f), str(v.dbc), str(v.signals) if v.signals else None,
                                    pure=False)
            self.futures[(kind, sha)] = fut

    def take(self, kind: str, new: list) -> dict:
        """sha256 -> future of one vehicle's new files of ``kind``; the window is topped up."""
        out = {sha: self.futures.pop((kind, sha)) for _, sha in new if (kind, sha) in self.futures}
        self._fill()
        return out
