"""The pieces a replay drives: each segment split into an electric head and a petrol tail.

The paper's x_s is the share of segment s driven electric. SUMO's mode controller
(:class:`pipeline.sumo.ModeController`) switches whole "segments" one step before they are
reached, so :class:`FractionIndex` presents each segment to it as two pieces: the *head* (the
first x·L metres, electric) and the *tail* (``<segment>#petrol``, always petrol). The head spans
the whole segment until the controller asks for its mode, one step before entry, when the
strategy decides and the split point is set (see :mod:`pipeline.validate.replay`). A minimum
electric speed (the shipped file's ``ev_min_speed_ms``, :func:`pipeline.vehicle.electric_now`)
presents the head as the tail while the car stands or creeps.
"""

from __future__ import annotations

import bisect
from collections.abc import Callable

from pipeline.vehicle import electric_now

#: Suffix of a segment's petrol tail piece.
TAIL = "#petrol"


def base_segment(piece: str | None) -> str | None:
    """The segment a piece belongs to."""
    if not isinstance(piece, str):  # None (an edge without segment; NaN once in a DataFrame)
        return None
    return piece[: -len(TAIL)] if piece.endswith(TAIL) else piece


class FractionIndex:
    """Segment lookup (``locate`` / ``on_edge`` like :class:`pipeline.simulate.segmap.SegmentIndex`)
    whose segments are split into an electric head of x·L metres and a petrol tail.

    Parameters
    ----------
    rows : iterable of (segment_id, sumo_edge_id, edge_start_m, edge_end_m, seg_start_m, seg_end_m)
    lengths : dict
        Segment length (m); defaults to the largest ``seg_end_m`` seen.
    """

    def __init__(self, rows, lengths: dict[str, float] | None = None):
        self._ranges: dict[str, list[tuple[float, float, str, float, float]]] = {}
        self.length: dict[str, float] = dict(lengths or {})
        for seg, edge, e0, e1, s0, s1 in rows:
            e0, e1 = float(e0), float(e1)
            s0 = 0.0 if s0 is None else float(s0)
            s1 = (s0 + e1 - e0) if s1 is None else float(s1)
            self._ranges.setdefault(str(edge), []).append((min(e0, e1), max(e0, e1), str(seg), s0, s1))
            self.length[str(seg)] = max(self.length.get(str(seg), 0.0), s1)
        for lst in self._ranges.values():
            lst.sort()
        self.fraction: dict[str, float] = {}
        #: When set and true, every piece is petrol (the budget guard: the energy is spent).
        self.exhausted: Callable[[], bool] | None = None
        #: The car's speed at the last step and the run's minimum electric speed (0: no rule).
        self.speed_ms: float | None = None
        self.min_speed_ms = 0.0

    @classmethod
    def from_db(cls, con) -> "FractionIndex":
        rows = con.execute(
            "SELECT m.segment_id, m.sumo_edge_id, m.edge_start_m, m.edge_end_m, m.seg_start_m, m.seg_end_m "
            "FROM segment_sumo m WHERE m.edge_start_m IS NOT NULL ORDER BY m.sumo_edge_id, m.edge_start_m").fetchall()
        lengths = dict(con.execute("SELECT segment_id, length_m FROM segments").fetchall())
        return cls(rows, lengths)

    def reset(self, min_speed_ms: float = 0.0) -> None:
        """Forget the fractions, the guard and the speed (a new run, with its minimum electric speed)."""
        self.fraction.clear()
        self.exhausted = None
        self.speed_ms, self.min_speed_ms = None, float(min_speed_ms)

    def edges(self) -> list[str]:
        return list(self._ranges)

    def on_edge(self, edge: str) -> list[tuple[str, float, float]]:
        """Pieces on an edge, sorted by start (head before tail where they start together)."""
        out = []
        spent = self.exhausted is not None and self.exhausted()
        # standing or creeping: the electric heads are driven petrol for the coming step
        spent = spent or not electric_now(True, self.speed_ms, self.min_speed_ms)
        for e0, e1, seg, s0, s1 in self._ranges.get(edge, []):
            if spent:  # new piece ids, so the controller asks again (and hears "petrol")
                out.append((seg + TAIL, e0, e1))
                continue
            x = self.fraction.get(seg)
            if x is None or x >= 1.0:
                out.append((seg, e0, e1))
                continue
            split = x * self.length.get(seg, s1)
            if split > s0:
                cut = e0 + (min(split, s1) - s0) / max(s1 - s0, 1e-9) * (e1 - e0)
                out.append((seg, e0, cut))
                if split < s1:
                    out.append((seg + TAIL, cut, e1))
            else:
                out.append((seg + TAIL, e0, e1))
        return out

    def locate(self, edge: str, pos: float, next_edge: str | None = None) -> str | None:
        """The piece at a lane position (internal ``:`` edges: the start of ``next_edge``)."""
        if edge.startswith(":"):
            if next_edge is None:
                return None
            edge, pos = next_edge, 0.0
        pieces = self.on_edge(edge)
        if not pieces:
            return None
        starts = [a for _, a, _ in pieces]
        i = bisect.bisect_right(starts, pos + 1e-9) - 1
        return pieces[max(i, 0)][0]
