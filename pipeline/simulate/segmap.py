"""Where on the segment network a SUMO position is: (edge, lane position) -> segment_id.

Built from ``segment_sumo`` rows (``segment_id, sumo_edge_id, edge_start_m, edge_end_m``). A
SUMO edge may hold several segments (cut every 100 m) and a segment may span several edges.
Junction-internal ``:`` edges belong to the segment that starts the next route edge, which is
what :meth:`SegmentIndex.locate` returns for them.

Without a built network (the harness on a bare SUMO net), :meth:`SegmentIndex.from_sumo_net`
makes pseudo-segments by cutting every passenger edge into equal pieces of at most
``max_segment_m`` (``<edge>@<k>``).
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Iterable
from pathlib import Path


class SegmentIndex:
    """Lookup of segments by SUMO edge and lane position.

    Parameters
    ----------
    rows : iterable of (segment_id, sumo_edge_id, edge_start_m, edge_end_m)
    """

    def __init__(self, rows: Iterable[tuple[str, str, float, float]]):
        by_edge: dict[str, list[tuple[float, float, str]]] = {}
        for seg, edge, a, b in rows:
            a, b = float(a), float(b)
            by_edge.setdefault(str(edge), []).append((min(a, b), max(a, b), str(seg)))
        self._edges: dict[str, list[tuple[str, float, float]]] = {}
        self._starts: dict[str, list[float]] = {}
        for e, lst in by_edge.items():
            lst.sort()
            self._edges[e] = [(s, a, b) for a, b, s in lst]
            self._starts[e] = [a for a, _, _ in lst]

    @classmethod
    def from_db(cls, con) -> "SegmentIndex":
        """From the ``segment_sumo`` table of a built network."""
        rows = con.execute(
            "SELECT segment_id, sumo_edge_id, edge_start_m, edge_end_m FROM segment_sumo "
            "WHERE edge_start_m IS NOT NULL ORDER BY sumo_edge_id, edge_start_m, segment_id"
        ).fetchall()
        return cls(rows)

    @classmethod
    def from_sumo_net(cls, net_path: str | Path, max_segment_m: float = 100.0) -> "SegmentIndex":
        """Pseudo-segments on a bare SUMO net: each passenger edge cut into equal pieces."""
        # sumolib: start-up time; only the SUMO steps read nets with it
        import sumolib

        net = sumolib.net.readNet(str(net_path))
        rows = []
        for e in net.getEdges():
            if not e.allows("passenger"):
                continue
            length = e.getLength()
            n = max(1, math.ceil(length / max_segment_m))
            for k in range(n):
                rows.append((f"{e.getID()}@{k}", e.getID(), length * k / n, length * (k + 1) / n))
        return cls(rows)

    def edges(self) -> list[str]:
        """SUMO edges that carry at least one segment."""
        return list(self._edges)

    def on_edge(self, edge: str) -> list[tuple[str, float, float]]:
        """``[(segment_id, start_m, end_m), ...]`` on an edge, sorted by start; [] if none."""
        return self._edges.get(edge, [])

    def locate(self, edge: str, pos: float, next_edge: str | None = None) -> str | None:
        """The segment at a lane position.

        Parameters
        ----------
        edge : str
            SUMO edge id; a junction-internal edge (``:...``) is resolved to the start of
            ``next_edge``.
        pos : float
            Metres along the lane.
        next_edge : str, optional
            The next normal edge of the route (needed on internal edges).

        Returns
        -------
        str or None
            None when the edge carries no segment.
        """
        if edge.startswith(":"):
            if next_edge is None:
                return None
            edge, pos = next_edge, 0.0
        segs = self._edges.get(edge)
        if not segs:
            return None
        # The last piece starting at or before pos (a piece once entered holds until the next).
        i = bisect.bisect_right(self._starts[edge], pos + 1e-9) - 1
        if i < 0:
            return segs[0][0]
        return segs[i][0]
