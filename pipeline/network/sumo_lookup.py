"""Using the segment <-> SUMO mapping: the net file, routes for segment sequences, positions.

The simulator converts SUMO positions to segments every step; :class:`SumoPositionMapper`
holds, per SUMO edge, the sorted ranges of ``segment_sumo`` so that one lookup is a dict hit
and a binary search.
"""

from __future__ import annotations

import bisect
import functools
from pathlib import Path

import duckdb

from pipeline.errors import KerbError
from pipeline.network.store import require_network


def sumo_net_path(con: duckdb.DuckDBPyConnection) -> Path:
    """Path of the SUMO ``.net.xml`` built with the network.

    Raises
    ------
    KerbError
        When the network was built without SUMO or the file has gone.
    """
    m = require_network(con)
    p = m.get("sumo_net")
    if not p:
        raise KerbError("the network was built without a SUMO net (rebuild without --no-sumo)")
    path = Path(p)
    if not path.exists():
        raise KerbError(f"{path}: SUMO net missing (rebuild the network)")
    return path


@functools.lru_cache(maxsize=2)
def _read_net(path: str, mtime: float):
    # sumolib: start-up time; only the SUMO steps read nets with it
    import sumolib

    return sumolib.net.readNet(path, withInternal=False)


def load_sumo_net(con: duckdb.DuckDBPyConnection):
    """The SUMO net as a ``sumolib.net.Net`` (cached per file and modification time)."""
    p = sumo_net_path(con)
    return _read_net(str(p), p.stat().st_mtime)


class SumoPositionMapper:
    """Fast SUMO (edge, lane position) -> (segment_id, offset along the segment) conversion.

    Parameters
    ----------
    con : duckdb.DuckDBPyConnection
        Database with a built network; the mapping is read once.

    Notes
    -----
    Junction-internal edges (ids starting with ``:``) are not mapped; callers attribute them to
    the next segment (see the brief on emission-class switching). A position in a gap between
    ranges of one edge goes to the nearest range.
    """

    def __init__(self, con: duckdb.DuckDBPyConnection):
        require_network(con)
        rows = con.execute(
            "SELECT sumo_edge_id, edge_start_m, edge_end_m, segment_id, seg_start_m, seg_end_m "
            "FROM segment_sumo ORDER BY sumo_edge_id, edge_start_m, segment_id"
        ).fetchall()
        self._starts: dict[str, list[float]] = {}
        self._ranges: dict[str, list[tuple]] = {}
        self._by_segment: dict[str, list[tuple]] = {}
        for edge, e0, e1, sid, s0, s1 in rows:
            self._starts.setdefault(edge, []).append(e0)
            self._ranges.setdefault(edge, []).append((e0, e1, sid, s0, s1))
            self._by_segment.setdefault(sid, []).append((s0, s1, edge, e0, e1))
        for ranges in self._by_segment.values():
            ranges.sort()

    def __contains__(self, edge_id: str) -> bool:
        return edge_id in self._ranges

    def segments_of_edge(self, edge_id: str) -> list[str]:
        """Segments covering ``edge_id`` in driving order."""
        return [r[2] for r in self._ranges.get(edge_id, [])]

    def lookup(self, edge_id: str, pos_m: float) -> tuple[str, float] | None:
        """The segment at ``pos_m`` metres along SUMO edge ``edge_id`` and the offset into it.

        Returns
        -------
        (segment_id, offset_m) or None
            None for unmapped (e.g. junction-internal) edges.
        """
        ranges = self._ranges.get(edge_id)
        if not ranges:
            return None
        i = bisect.bisect_right(self._starts[edge_id], pos_m) - 1
        best = None
        for j in (i, i + 1):
            if 0 <= j < len(ranges):
                e0, e1, sid, s0, s1 = ranges[j]
                gap = 0.0 if e0 <= pos_m <= e1 else min(abs(pos_m - e0), abs(pos_m - e1))
                if best is None or gap < best[0]:
                    best = (gap, ranges[j])
        e0, e1, sid, s0, s1 = best[1]
        t = 0.0 if e1 <= e0 else min(max((pos_m - e0) / (e1 - e0), 0.0), 1.0)
        return sid, s0 + t * (s1 - s0)


    def to_sumo(self, segment_id: str, offset_m: float) -> tuple[str, float] | None:
        """The inverse: SUMO ``(edge_id, lane position)`` at ``offset_m`` metres into a segment.

        Returns None for a segment without mapping; an offset in an unmapped stretch (a junction
        area) goes to the nearest mapped range.
        """
        ranges = self._by_segment.get(segment_id)
        if not ranges:
            return None
        s0, s1, edge, e0, e1 = min(
            ranges, key=lambda r: 0.0 if r[0] <= offset_m <= r[1] else min(abs(offset_m - r[0]), abs(offset_m - r[1]))
        )
        t = 0.0 if s1 <= s0 else min(max((offset_m - s0) / (s1 - s0), 0.0), 1.0)
        return edge, e0 + t * (e1 - e0)


_MAPPERS: dict[tuple[int, str], SumoPositionMapper] = {}


def segments_for_sumo_position(con: duckdb.DuckDBPyConnection, edge_id: str, pos_m: float):
    """``(segment_id, offset_m)`` at ``pos_m`` along SUMO edge ``edge_id`` (None if unmapped).

    Uses a :class:`SumoPositionMapper` cached per connection and network fingerprint; for many
    lookups keep your own mapper instance.
    """
    fp = require_network(con)["fingerprint"]
    key = (id(con), fp)
    mapper = _MAPPERS.get(key)
    if mapper is None:
        _MAPPERS.clear()
        mapper = _MAPPERS[key] = SumoPositionMapper(con)
    return mapper.lookup(edge_id, pos_m)
