"""The SUMO route that drives a sequence of segments (a matched trip, a stored route).

Each segment is mapped onto one or more SUMO edges (``segment_sumo``, in driving order by
``seg_start_m``). Chaining those edges is not yet a route: where two consecutive edges are not
joined by a connection, something has to fill the gap, and the shortest path between the two
edges can be a long loop. Measured on the Dublin validation history (issue #13): every gap
between edges of consecutive matched segments came from edges the segment network does not
have (the Aston Quay bus gate, ``motor_vehicle=no``: osmnx's drive filter drops it, netconvert
lets cars through), where the matched segments and the simulator's own truth fall back onto the
neighbouring Burgh Quay stub; the shortest path from that stub to the next matched edge was a
1.2 km loop the driver never drove, and from the quay's last edge a 0.3 km detour.

So the route is chosen, not chained: among the candidate edges (every mapped piece of every
segment, in order), the route keeps a subsequence and joins consecutive kept edges by a direct
connection or the shortest path between them, minimising the metres driven plus, for every
piece left out, :data:`DROP_PENALTY` times its mapped length. A piece is only ever left out
where reaching it costs a detour longer than that (a connected sequence keeps every edge), and
both what was left out and every filled gap are reported (:class:`SegmentRoute`), with the
kind of gap: ``match_gap`` (the segments around it are not successors in the segment graph:
the segment sequence itself has a hole) or ``mapping`` (they are successors, but their SUMO
edges are not joined: a short SUMO stub that carries no segment, or a missing connection).

The route starts where the first segment is entered and ends where the last one is left
(``depart_pos`` / ``arrival_pos`` on the first and last edge, from the share of those segments
driven), not at the ends of edges that hold other segments too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import duckdb

from pipeline.network.sumo_lookup import load_sumo_net

#: Metres of detour that one metre of a segment's mapped piece is worth keeping (see the module
#: docstring): a piece is left out only where driving it costs more than 3 times its length extra.
DROP_PENALTY = 3.0
#: How many candidate edges ahead a route may jump when it leaves pieces out.
WINDOW = 8
#: Longest gap fill searched (m): beyond it two edges count as not joinable.
MAX_FILL_M = 5000.0


@dataclass
class Fill:
    """A gap between two consecutive route edges, filled by the shortest path between them."""

    after: str          # segment of the edge before the gap
    before: str         # segment of the edge after it
    edges: tuple[str, ...]
    length_m: float
    kind: str           # "match_gap" or "mapping" (see the module docstring)


@dataclass
class SegmentRoute:
    """A segment sequence's SUMO route and how it was built."""

    edges: list[str]
    depart_pos: float | None = None     # lane position on edges[0] (None: the edge's start)
    arrival_pos: float | None = None    # lane position on edges[-1] (None: the edge's end)
    unmapped: list[str] = field(default_factory=list)          # segments without any SUMO edge
    dropped: list[tuple[str, str]] = field(default_factory=list)  # (segment, edge) pieces left out
    fills: list[Fill] = field(default_factory=list)

    def summary(self) -> dict:
        """Counts for reports: edges, unmapped segments, pieces left out, gap fills by kind."""
        kinds: dict[str, int] = {}
        for f in self.fills:
            kinds[f.kind] = kinds.get(f.kind, 0) + 1
        return {"edges": len(self.edges), "unmapped_segments": len(self.unmapped),
                "dropped_pieces": len(self.dropped), "fills": len(self.fills),
                "fill_edges": sum(len(f.edges) for f in self.fills),
                "fill_m": round(sum(f.length_m for f in self.fills), 1), "fills_by_kind": kinds}


def summarise_routes(routes) -> dict:
    """:meth:`SegmentRoute.summary` added up over ``routes`` (None entries skipped), with ``trips``."""
    out: dict = {"trips": 0, "edges": 0, "unmapped_segments": 0, "dropped_pieces": 0, "fills": 0, "fill_edges": 0,
                 "fill_m": 0.0, "fills_by_kind": {}}
    for r in routes:
        if r is None:
            continue
        out["trips"] += 1
        for k, v in r.summary().items():
            if k == "fills_by_kind":
                for kind, n in v.items():
                    out[k][kind] = out[k].get(kind, 0) + n
            else:
                out[k] += v
    out["fill_m"] = round(out["fill_m"], 1)
    return out


@dataclass
class _Piece:
    edge: str
    owner: int          # index of the (first) segment mapped there
    last: int           # index of the last segment mapped there (merged runs)
    mapped_m: float     # segment metres mapped onto the edge
    e0: float           # lane position where the first owner's piece starts
    e1: float           # ... where the last owner's piece ends


def _pieces(ids: list[str], rows: dict[str, list[tuple]], start_m: float, end_m: float | None) -> list[_Piece]:
    """Candidate edges in driving order; the first segment's pieces before ``start_m`` and the last
    segment's after ``end_m`` (segment metres) are not driven."""
    out: list[_Piece] = []
    n = len(ids)
    for i, sid in enumerate(ids):
        for edge, s0, s1, e0, e1 in rows.get(sid, []):
            if i == 0 and s1 <= start_m:
                continue
            if i == n - 1 and end_m is not None and s0 >= end_m:
                continue
            lo = _interp(start_m, s0, s1, e0, e1) if i == 0 else e0
            hi = _interp(end_m, s0, s1, e0, e1) if i == n - 1 and end_m is not None else e1
            if out and out[-1].edge == edge:
                p = out[-1]
                p.last, p.mapped_m, p.e1 = i, p.mapped_m + (s1 - s0), hi
            else:
                out.append(_Piece(edge, i, i, s1 - s0, lo, hi))
    return out


def _interp(x: float, s0: float, s1: float, e0: float, e1: float) -> float:
    t = 0.0 if s1 <= s0 else min(max((x - s0) / (s1 - s0), 0.0), 1.0)
    return e0 + t * (e1 - e0)


def route_for_segments(con: duckdb.DuckDBPyConnection, segment_ids, first_fraction: float = 1.0,
                       last_fraction: float = 1.0, net=None, drop_penalty: float = DROP_PENALTY) -> SegmentRoute:
    """The SUMO route that drives ``segment_ids`` (see the module docstring).

    Parameters
    ----------
    con : duckdb.DuckDBPyConnection
        Database with a built network (``segment_sumo``, ``segments``, ``segment_successors``).
    segment_ids : sequence of str
        The segments in driving order (consecutive repeats allowed).
    first_fraction, last_fraction : float
        Share of the first / last segment driven (``matched_segments.fraction``): the trip
        starts ``(1 - first_fraction)`` of the first segment in and ends ``last_fraction`` of
        the last one in.
    net : sumolib.net.Net, optional
        The network's SUMO net (read from the database when not given).
    drop_penalty : float
        :data:`DROP_PENALTY`; ``inf`` keeps every piece and fills every gap with the shortest
        path (plain chaining, the route before issue #13: ``python -m bench route`` compares).

    Returns
    -------
    SegmentRoute
        ``edges`` empty when no segment has a SUMO edge.
    """
    ids = list(segment_ids)
    if not ids:
        return SegmentRoute([])
    rows: dict[str, list[tuple]] = {}
    for sid, edge, s0, s1, e0, e1 in con.execute(
            "SELECT segment_id, sumo_edge_id, seg_start_m, seg_end_m, edge_start_m, edge_end_m FROM segment_sumo "
            "WHERE segment_id IN (SELECT unnest(?)) ORDER BY segment_id, seg_start_m", [ids]).fetchall():
        rows.setdefault(sid, []).append((edge, float(s0), float(s1), float(e0), float(e1)))
    lengths = dict(con.execute("SELECT segment_id, length_m FROM segments WHERE segment_id IN (SELECT unnest(?))",
                               [ids]).fetchall())
    succ: dict[str, set[str]] = {}
    for a, b in con.execute("SELECT segment_id, next_segment_id FROM segment_successors "
                            "WHERE segment_id IN (SELECT unnest(?))", [ids]).fetchall():
        succ.setdefault(a, set()).add(b)
    unmapped = list(dict.fromkeys(s for s in ids if s not in rows))
    start_m = (1.0 - min(max(first_fraction, 0.0), 1.0)) * float(lengths.get(ids[0], 0.0))
    end_m = None if last_fraction >= 1.0 else max(last_fraction, 0.0) * float(lengths.get(ids[-1], 0.0))
    pieces = _pieces(ids, rows, start_m, end_m)
    if not pieces:
        return SegmentRoute([], unmapped=unmapped)
    net = net if net is not None else load_sumo_net(con)
    keep, paths = _choose(pieces, net, drop_penalty)
    edges: list[str] = []
    fills: list[Fill] = []
    for j, k in zip(keep, keep[1:]):
        a, b = pieces[j], pieces[k]
        if not edges:
            edges.append(a.edge)
        path = paths.get((a.edge, b.edge), ())
        if path:
            between = ids[a.last:b.owner + 1]
            joined = all(y == x or y in succ.get(x, ()) for x, y in zip(between, between[1:]))
            fills.append(Fill(ids[a.last], ids[b.owner], tuple(path), round(_length(net, path), 2),
                              "mapping" if joined else "match_gap"))
            edges.extend(path)
        if b.edge != edges[-1]:
            edges.append(b.edge)
    if not edges:
        edges = [pieces[keep[0]].edge]
    kept = set(keep)
    dropped = [(ids[p.owner], p.edge) for i, p in enumerate(pieces) if i not in kept]
    first, last = pieces[keep[0]], pieces[keep[-1]]
    depart = first.e0 if first.e0 > 0.5 else None
    arrival = last.e1 if last.e1 < net.getEdge(last.edge).getLength() - 0.5 else None
    if len(edges) == 1 and depart is not None and arrival is not None and arrival <= depart + 1.0:
        arrival = None  # a trip inside one edge: drive to its end rather than give SUMO an empty trip
    return SegmentRoute(edges, depart, arrival, unmapped, dropped, fills)


def sumo_route_for_segments(con: duckdb.DuckDBPyConnection, segment_ids) -> list[str]:
    """SUMO edges to drive along a sequence of segments, whole first and last segments included
    (the edges of :func:`route_for_segments`, which also says where gaps were filled, which
    pieces were left out and which segments have no SUMO edge).

    Parameters
    ----------
    con : duckdb.DuckDBPyConnection
    segment_ids : sequence of str

    Returns
    -------
    list of str
        SUMO edge ids (may still be disconnected where the net has no path).
    """
    return route_for_segments(con, segment_ids).edges


def _length(net, edges) -> float:
    return float(sum(net.getEdge(e).getLength() for e in edges))


def _choose(pieces: list[_Piece], net, drop_penalty: float) -> tuple[list[int], dict]:
    """The kept subsequence of ``pieces`` (indices) and the fill paths it uses: a shortest path
    over (piece -> a later piece within :data:`WINDOW`), cost = metres driven + penalties."""
    n = len(pieces)
    pen = [0.0 if math.isinf(drop_penalty) else drop_penalty * p.mapped_m for p in pieces]
    cum = [0.0]
    for x in pen:
        cum.append(cum[-1] + x)
    paths: dict[tuple[str, str], tuple[str, ...] | None] = {}

    def link(a: str, b: str) -> float | None:
        """Metres between the end of edge a and the start of b (None: not joinable)."""
        if a == b:
            return 0.0
        if (a, b) not in paths:
            ea, eb = net.getEdge(a), net.getEdge(b)
            if eb in ea.getOutgoing():
                paths[(a, b)] = ()
            else:
                path, _ = net.getShortestPath(ea, eb, maxCost=MAX_FILL_M, vClass="passenger")
                paths[(a, b)] = tuple(e.getID() for e in path[1:-1]) if path else None
        p = paths[(a, b)]
        return None if p is None else _length(net, p)

    if math.isinf(drop_penalty):  # keep everything: plain chaining
        for a, b in zip(pieces, pieces[1:]):
            link(a.edge, b.edge)
        return list(range(n)), {k: v for k, v in paths.items() if v}
    inf = float("inf")
    # cost[k]: best cost of a route whose last kept piece is k (every piece before the first
    # kept one left out, with its penalty).
    cost = [cum[k] + net.getEdge(pieces[k].edge).getLength() for k in range(n)]
    back = [-1] * n
    for k in range(1, n):
        for j in range(max(0, k - WINDOW), k):
            if cost[j] == inf:
                continue
            gap = link(pieces[j].edge, pieces[k].edge)
            if gap is None:
                continue
            c = cost[j] + gap + (cum[k] - cum[j + 1]) + (0.0 if pieces[j].edge == pieces[k].edge else
                                                          net.getEdge(pieces[k].edge).getLength())
            if c < cost[k]:
                cost[k], back[k] = c, j
    end = min(range(n), key=lambda k: (cost[k] + cum[n] - cum[k + 1], -k))
    keep = [end]
    while back[keep[-1]] >= 0:
        keep.append(back[keep[-1]])
    keep.reverse()
    return keep, {k: v for k, v in paths.items() if v}


def segments_on_route(mapper, edges, depart_pos: float | None = None, arrival_pos: float | None = None,
                      sliver_m: float = 1.0) -> list[str]:
    """The segments a car on ``edges`` passes from ``depart_pos`` to ``arrival_pos``, in order.

    Parameters
    ----------
    mapper : pipeline.network.sumo_lookup.SumoPositionMapper
    edges : sequence of str
    depart_pos, arrival_pos : float, optional
        Lane positions on the first / last edge (None: its start / end).
    sliver_m : float
        Ranges shorter than this (lane metres) are left aside: netconvert's stubs of a few
        decimetres between close junctions carry slivers of the segments around them, which no
        car drives as that segment.
    """
    out: list[str] = []
    last = len(edges) - 1
    for i, e in enumerate(edges):
        for e0, e1, sid, _, _ in mapper._ranges.get(e, []):
            if e1 - e0 < sliver_m:
                continue
            if i == 0 and depart_pos is not None and e1 <= depart_pos + 1e-6:
                continue
            if i == last and arrival_pos is not None and e0 >= arrival_pos - 1e-6:
                continue
            if not out or out[-1] != sid:
                out.append(sid)
    return out


def end_fractions(con: duckdb.DuckDBPyConnection, trip_id: str, segment_ids) -> tuple[float, float]:
    """Share of a matched trip's first and last segment driven (``matched_segments.fraction`` of
    the first entry of ``segment_ids[0]`` and the last entry of ``segment_ids[-1]``; 1 when the
    segment is not matched at that end, e.g. a trimmed sequence's)."""
    ids = list(segment_ids)
    if not ids:
        return 1.0, 1.0
    rows = con.execute("SELECT segment_id, coalesce(fraction, 1.0) FROM matched_segments WHERE trip_id = ? "
                       "ORDER BY t_enter NULLS LAST, coalesce(piece, 0), seq", [trip_id]).fetchall()
    first = next((f for s, f in rows if s == ids[0]), 1.0)
    last = next((f for s, f in reversed(rows) if s == ids[-1]), 1.0)
    return float(first), float(last)
