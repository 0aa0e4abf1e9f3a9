"""Quality checks of a built network's SUMO mapping (used by the tests and ``bench``).

Two questions other stages care about:

- *positions*: a SUMO (edge, lane position) converted with :class:`SumoPositionMapper` to
  (segment, offset) should be the same place on the ground (metres apart = lane offset);
- *routes*: a walk through ``segment_successors`` turned into SUMO edges should be drivable
  (consecutive edges connected in the net), before and after :func:`sumo_route_for_segments`
  fills gaps.
"""

from __future__ import annotations

import random

import duckdb
import numpy as np
import shapely

from pipeline.geometry import GEOD
from pipeline.network.store import segment_graph
from pipeline.network.sumo_lookup import SumoPositionMapper, load_sumo_net
from pipeline.network.sumo_route import sumo_route_for_segments


def _passenger_point(net, edge_id: str, pos_m: float):
    """Lon/lat at lane position ``pos_m`` (lane-length metres) on the edge's first passenger lane."""
    # sumolib: start-up time; only the SUMO steps read nets with it
    from sumolib.geomhelper import positionAtShapeOffset

    lane = next(ln for ln in net.getEdge(edge_id).getLanes() if ln.allows("passenger"))
    shape = lane.getShape()
    x, y = positionAtShapeOffset(shape, pos_m * shapely.LineString(shape).length / max(lane.getLength(), 1e-9))
    return net.convertXY2LonLat(x, y)


def position_roundtrip(con: duckdb.DuckDBPyConnection, samples: int = 300, seed: int = 0) -> dict:
    """Distance on the ground between a SUMO position and the (segment, offset) it maps to.

    Samples ``samples`` mapping rows longer than 5 m, takes the middle of each edge range,
    converts it with :class:`SumoPositionMapper`, and measures the WGS84 distance between
    the SUMO lane point and the point at that offset along the segment.

    Returns
    -------
    dict
        ``n, same_segment`` (share mapped back to the row's segment), ``median_m, p90_m, p95_m, max_m``.
    """
    net = load_sumo_net(con)
    mapper = SumoPositionMapper(con)
    geod = GEOD
    rows = con.execute(
        "SELECT sumo_edge_id, edge_start_m, edge_end_m, segment_id FROM segment_sumo "
        "WHERE edge_end_m - edge_start_m > 5 ORDER BY segment_id, sumo_edge_id"
    ).fetchall()
    rows = random.Random(seed).sample(rows, min(samples, len(rows)))
    geoms = dict(
        (sid, (length, shapely.from_wkb(bytes(g))))
        for sid, length, g in con.execute(
            "SELECT segment_id, length_m, geometry FROM segments WHERE segment_id IN (SELECT unnest(?))",
            [[r[3] for r in rows]],
        ).fetchall()
    )
    dists, same = [], 0
    for edge, e0, e1, sid in rows:
        pos = 0.5 * (e0 + e1)
        got, off = mapper.lookup(edge, pos)
        same += got == sid
        lon, lat = _passenger_point(net, edge, pos)
        length, g = geoms.get(got) or (None, None)
        if g is None:
            length, g = geoms[sid]
            got = sid
            off = length / 2
        p = g.interpolate(off / length, normalized=True)
        dists.append(geod.inv(lon, lat, p.x, p.y)[2])
    d = np.asarray(dists)
    return {
        "n": len(rows),
        "same_segment": round(same / max(len(rows), 1), 4),
        "median_m": round(float(np.median(d)), 2),
        "p90_m": round(float(np.percentile(d, 90)), 2),
        "p95_m": round(float(np.percentile(d, 95)), 2),
        "max_m": round(float(d.max()), 2),
    }


def route_connectivity(con: duckdb.DuckDBPyConnection, walks: int = 100, steps: int = 20, seed: int = 0) -> dict:
    """How drivable SUMO routes of random segment walks are.

    Returns
    -------
    dict
        ``walks, pairs_raw, connected_raw`` (consecutive mapped edges joined by a connection),
        ``pairs, connected`` (the same after :func:`sumo_route_for_segments`), and
        ``length_ratio`` (median SUMO route length / segment walk length; below 1 because SUMO
        edges stop where junction areas begin, above ~1.2 would mean detours).
    """
    g = segment_graph(con)
    net = load_sumo_net(con)
    per_seg: dict[str, list[str]] = {}
    for sid, edge in con.execute("SELECT segment_id, sumo_edge_id FROM segment_sumo ORDER BY segment_id, seg_start_m").fetchall():
        per_seg.setdefault(sid, []).append(edge)
    rng = random.Random(seed)
    nodes = sorted(g.nodes)
    raw_pairs = raw_ok = pairs = ok = 0
    ratios = []
    for _ in range(walks):
        path = [rng.choice(nodes)]
        while len(path) < steps and list(g.successors(path[-1])):
            path.append(rng.choice(sorted(g.successors(path[-1]))))
        raw: list[str] = []
        for sid in path:
            for e in per_seg.get(sid, []):
                if not raw or raw[-1] != e:
                    raw.append(e)
        connected = [net.getEdge(b) in net.getEdge(a).getOutgoing() for a, b in zip(raw, raw[1:])]
        raw_pairs, raw_ok = raw_pairs + len(connected), raw_ok + sum(connected)
        route = sumo_route_for_segments(con, path)
        connected = [net.getEdge(b) in net.getEdge(a).getOutgoing() for a, b in zip(route, route[1:])]
        pairs, ok = pairs + len(connected), ok + sum(connected)
        walk_m = sum(g.nodes[s]["length_m"] for s in path)
        if route and walk_m > 0:
            ratios.append(sum(net.getEdge(e).getLength() for e in route) / walk_m)
    return {
        "walks": walks,
        "pairs_raw": raw_pairs,
        "connected_raw": round(raw_ok / max(raw_pairs, 1), 4),
        "pairs": pairs,
        "connected": round(ok / max(pairs, 1), 4),
        "length_ratio": round(float(np.median(ratios)), 3) if ratios else None,
    }
