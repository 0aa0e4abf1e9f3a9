"""From the osmnx graph to segments and their successors.

A *segment* is one of the equal parts of a junction-to-junction edge of the simplified,
directed osmnx graph, each at most ``max_segment_m`` long (paper, "Problem Statement").

Identity rule (stable across rebuilds and edits elsewhere in the map)
---------------------------------------------------------------------
``segment_id = f"{way}:{u}-{v}:{part}"`` where

- ``u``, ``v`` are the OSM node ids of the edge's junctions (osmnx keeps real OSM node ids);
- ``way`` is the *smallest* OSM way id among the ways the simplified edge runs along (osmnx
  merges consecutive ways between junctions, ``osmid`` becomes a list). The smallest id does not
  depend on list order or direction, so a two-way road's reverse twin carries the same way id;
- ``part`` is the 0-based index of the piece along the edge (direction of travel).

Two different edges with the same ``(way, u, v)`` (a way that loops back through the same two
junctions) get a suffix ``~<8 hex>`` from a hash of their coordinates, which is again a function
of OSM content only. Row order never enters an id.

``from_node``/``to_node`` of every piece are the edge's junctions ``u``/``v``; ``part`` and
``n_parts`` say where along the edge the piece lies.
"""

from __future__ import annotations

import hashlib
from collections import defaultdict

import networkx as nx
import numpy as np
import pandas as pd
import shapely

from pipeline.geometry import GEOD, to_lonlat, to_metric, utm_epsg
from pipeline.network.edges import EdgeTable, edges_from_graph

#: Coordinates are compared at 1e-7 degree (~1 cm), the precision of OSM itself.
_COORD_DECIMALS = 7


def _apply(transformer, geoms):
    return shapely.transform(geoms, lambda xy: np.column_stack(transformer.transform(xy[:, 0], xy[:, 1])))


def segment_graph_edges(G: nx.MultiDiGraph, max_segment_m: float, way_tags: dict[int, dict] | None = None):
    """:func:`segment_edges` of an osmnx graph (simplified, WGS84); same returns."""
    return segment_edges(edges_from_graph(G), max_segment_m, way_tags)


def segment_edges(E: EdgeTable, max_segment_m: float, way_tags: dict[int, dict] | None = None):
    """Cut every edge into equal parts and build the successor relation.

    Parameters
    ----------
    E : EdgeTable
        The simplified directed graph (:mod:`pipeline.network.fastgraph` or
        :func:`pipeline.network.edges.edges_from_graph`).
    max_segment_m : float
        Largest allowed segment length in metres (> 0).
    way_tags : dict, optional
        OSM way id -> tags; ``highway``/``name`` are taken from the edge's representative way
        (the smallest id) when given, else from the graph's aggregated attributes.

    Returns
    -------
    segments : pandas.DataFrame
        One row per segment, columns of table ``segments`` (geometry as WKB bytes, WGS84).
    successors : pandas.DataFrame
        ``segment_id, next_segment_id``.
    crs : str
        The UTM CRS the lengths were measured in.
    graph_length_m, osmnx_length_m : float
        The graph's total length: geodesic (WGS84) and osmnx's spherical ``length`` sum.
    """
    way_tags = way_tags or {}
    crs = utm_epsg(*E.center)
    fwd, inv = to_metric(crs), to_lonlat(crs)
    n_e, cs = len(E), E.coord_start
    vert_edge = np.repeat(np.arange(n_e), np.diff(cs))
    mx, my = fwd.transform(E.lon, E.lat)
    geoms_m = shapely.linestrings(np.column_stack([mx, my]), indices=vert_edge)
    lengths = shapely.length(geoms_m)
    # The graph's own total, measured on the WGS84 ellipsoid. (osmnx's ``length`` attribute is a
    # haversine on a sphere of radius 6 371 009 m, which reads ~0.2 % short at 53-60 deg N; it is
    # reported beside it as ``osmnx_length_m``.)
    inner = vert_edge[1:] == vert_edge[:-1]
    _, _, d = GEOD.inv(E.lon[:-1][inner], E.lat[:-1][inner], E.lon[1:][inner], E.lat[1:][inner])
    graph_length_m = float(np.sum(d))
    osmnx_length_m = float(sum(E.osmnx_length_m.tolist()))

    w0 = np.array([w[0] for w in E.ways], dtype=np.int64)
    twin = _twins(E)
    edge_ids = _edge_ids(E, w0)

    n_parts = np.maximum(1, np.ceil(lengths / max_segment_m - 1e-12)).astype(np.int64)
    first = np.concatenate([[0], np.cumsum(n_parts)[:-1]])
    seg_edge = np.repeat(np.arange(n_e), n_parts)
    part = np.arange(len(seg_edge)) - first[seg_edge]
    n = n_parts[seg_edge]
    L = lengths[seg_edge]
    a, b = L * part / n, L * (part + 1) / n
    tags = [way_tags.get(int(w), {}) for w in w0]
    highway = [t.get("highway") or h for t, h in zip(tags, E.highway)]
    name = [t.get("name") or m for t, m in zip(tags, E.name)]
    eids = np.array(edge_ids, dtype=object)[seg_edge]
    sid = [f"{e}:{p}" for e, p in zip(eids, part.tolist())]
    tw = twin[seg_edge]
    rev_ok = (tw >= 0) & (n_parts[np.maximum(tw, 0)] == n)
    rev = [f"{edge_ids[t]}:{k - 1 - p}" if ok else None
           for ok, t, k, p in zip(rev_ok.tolist(), tw.tolist(), n.tolist(), part.tolist())]
    seg = pd.DataFrame({
        "segment_id": sid, "osm_way_id": w0[seg_edge], "from_node": E.u[seg_edge], "to_node": E.v[seg_edge],
        "part": part, "n_parts": n, "highway": [highway[i] for i in seg_edge.tolist()],
        "name": [name[i] for i in seg_edge.tolist()], "oneway": E.oneway[seg_edge], "reverse_segment_id": rev,
        "osm_way_ids": [E.ways[i] for i in seg_edge.tolist()], "edge_offset_m": a, "edge_length_m": L,
    })
    pieces_m = _pieces(geoms_m, mx, my, cs, lengths, n_parts, first, seg_edge, a, b)
    seg["length_m"] = shapely.length(pieces_m)
    seg["geometry"] = shapely.to_wkb(_apply(inv, pieces_m))
    successors = _successors(E, np.asarray(sid, dtype=object), first, n_parts, twin)
    return seg, successors, crs, graph_length_m, osmnx_length_m


def _twins(E: EdgeTable) -> np.ndarray:
    """Reverse twin of each edge (-1: none): the edge over the same ways with reversed coordinates.

    Coordinates are compared rounded to ``_COORD_DECIMALS``; among several matches the last in
    table order wins, an edge never is its own twin.
    """
    rl, rb = np.round(E.lon, _COORD_DECIMALS), np.round(E.lat, _COORD_DECIMALS)
    cs, nv = E.coord_start, np.diff(E.coord_start)
    wcode = pd.factorize(pd.Series([tuple(w) for w in E.ways], dtype=object))[0]
    idx = np.arange(len(E))
    A = pd.DataFrame({"i": idx, "u": E.u, "v": E.v, "w": wcode, "nv": nv})
    B = pd.DataFrame({"j": idx, "u": E.v, "v": E.u, "w": wcode, "nv": nv})
    pairs = A.merge(B, on=["u", "v", "w", "nv"])
    i, j = pairs["i"].to_numpy(), pairs["j"].to_numpy()
    k = nv[i]
    rep = np.repeat(np.arange(len(i)), k)
    pos = np.arange(len(rep)) - np.repeat(np.cumsum(k) - k, k)
    pi, pj = cs[i][rep] + pos, cs[j][rep] + (k[rep] - 1 - pos)
    same = (rl[pi] == rl[pj]) & (rb[pi] == rb[pj])
    ok = np.ones(len(i), dtype=bool)
    np.logical_and.at(ok, rep, same)
    twin = np.full(len(E), -1, dtype=np.int64)
    np.maximum.at(twin, i[ok], j[ok])
    twin[twin == idx] = -1
    return twin


def _edge_ids(E: EdgeTable, w0: np.ndarray) -> list[str]:
    """``way:u-v`` per edge, with a coordinate hash where that triple repeats (see module doc)."""
    base = [f"{w}:{u}-{v}" for w, u, v in zip(w0.tolist(), E.u.tolist(), E.v.tolist())]
    counts = defaultdict(int)
    for b in base:
        counts[b] += 1
    ids = list(base)
    for i, b in enumerate(base):
        if counts[b] > 1:
            s, e = E.coord_start[i], E.coord_start[i + 1]
            ck = tuple(map(tuple, np.round(np.column_stack([E.lon[s:e], E.lat[s:e]]), _COORD_DECIMALS)))
            ids[i] = f"{b}~{hashlib.sha1(repr(ck).encode()).hexdigest()[:8]}"
    if len(set(ids)) != len(ids):  # identical geometry twice: osmnx keeps true duplicates apart by key
        seen = defaultdict(int)
        fixed = []
        for eid in ids:
            fixed.append(eid if seen[eid] == 0 else f"{eid}~{seen[eid]}")
            seen[eid] += 1
        ids = fixed
    return ids


def _cumulative(mx, my, cs) -> np.ndarray:
    """Distance from each edge's start to each vertex, summed vertex by vertex as ``substring`` does."""
    nv = np.diff(cs)
    step = np.sqrt((mx[1:] - mx[:-1]) ** 2 + (my[1:] - my[:-1]) ** 2)
    cum = np.zeros(len(mx))
    order = np.argsort(-nv, kind="stable")
    neg = -nv[order]
    # Column by column (k-th vertex of every edge at once): the same left-to-right sums per edge.
    for k in range(1, int(nv.max()) if len(nv) else 0):
        sel = cs[order[: np.searchsorted(neg, -k, side="left")]] + k
        cum[sel] = cum[sel - 1] + step[sel - 1]
    return cum


def _pieces(geoms_m, mx, my, cs, lengths, n_parts, first, seg_edge, a, b) -> np.ndarray:
    """Metric geometry of every segment: ``shapely.ops.substring(edge, a, b)`` for all at once.

    A piece is its interpolated start, the edge's vertices strictly between ``a`` and ``b``
    (by the distance along the edge), and its interpolated end.
    """
    pieces = geoms_m[seg_edge].copy()
    multi = np.flatnonzero(n_parts[seg_edge] > 1)
    if not len(multi):
        return pieces
    cum = _cumulative(mx, my, cs)
    vert_edge = np.repeat(np.arange(len(n_parts)), np.diff(cs))
    k = np.arange(len(mx)) - cs[vert_edge]
    # Candidate interior vertices: not the last of their edge (substring never takes it), on cut edges.
    cand = np.flatnonzero((k < np.diff(cs)[vert_edge] - 1) & (n_parts[vert_edge] > 1))
    e, c = vert_edge[cand], cum[cand]
    n, L = n_parts[e], lengths[e]
    guess = np.clip(np.floor(c * n / np.where(L > 0, L, 1.0)).astype(np.int64), 0, n - 1)
    piece = np.full(len(cand), -1, dtype=np.int64)
    for off in (0, -1, 1):
        p = np.clip(guess + off, 0, n - 1)
        inside = (L * p / n < c) & (c < L * (p + 1) / n) & (piece < 0)
        piece[inside] = first[e[inside]] + p[inside]
    kept = piece >= 0
    vx, vy, vp, vk = mx[cand][kept], my[cand][kept], piece[kept], k[cand][kept]
    start = shapely.get_coordinates(shapely.line_interpolate_point(geoms_m[seg_edge[multi]], a[multi]))
    end = shapely.get_coordinates(shapely.line_interpolate_point(geoms_m[seg_edge[multi]], b[multi]))
    big = np.iinfo(np.int64).max
    gx = np.concatenate([start[:, 0], vx, end[:, 0]])
    gy = np.concatenate([start[:, 1], vy, end[:, 1]])
    gp = np.concatenate([multi, vp, multi])
    slot = np.concatenate([np.full(len(multi), -1), vk, np.full(len(multi), big)])
    order = np.lexsort((slot, gp))
    pieces[multi] = shapely.linestrings(np.column_stack([gx[order], gy[order]]),
                                        indices=np.searchsorted(multi, gp[order]))
    return pieces


def _successors(E: EdgeTable, sid: np.ndarray, first, n_parts, twin) -> pd.DataFrame:
    """Which segment may follow which.

    Inside an edge, part ``p`` is followed by ``p + 1``. The last part of edge ``u -> v`` is
    followed by the first part of every edge leaving ``v`` except its reverse twin; the twin
    (a U-turn) is allowed only when it is the one way out of ``v`` (a dead end).
    """
    n_seg = len(sid)
    last = first + n_parts - 1
    within = np.setdiff1d(np.arange(n_seg), last, assume_unique=True)
    idx = np.arange(len(E))
    pairs = pd.DataFrame({"i": idx, "node": E.v}).merge(pd.DataFrame({"j": idx, "node": E.u}), on="node")
    i, j = pairs["i"].to_numpy(), pairs["j"].to_numpy()
    is_twin = j == twin[i]
    others = np.bincount(i[~is_twin], minlength=len(E))
    keep = ~is_twin | (others[i] == 0)
    i, j = i[keep], j[keep]
    out = pd.DataFrame({
        "segment_id": np.concatenate([sid[within], sid[last[i]]]),
        "next_segment_id": np.concatenate([sid[within + 1], sid[first[j]]]),
    })
    return out.drop_duplicates(ignore_index=True)


def tables_digest(seg: pd.DataFrame, succ: pd.DataFrame) -> str:
    """SHA-256 (hex) of a ``segments`` frame (every column) and its successors, independent of row order.

    Compares two builds of a network bit for bit (geometry as WKB, floats by ``repr``), e.g. the
    array graph against osmnx's, or against a digest stored from an earlier version.
    """
    h = hashlib.sha256()
    s = seg.sort_values("segment_id", kind="stable")
    for col in sorted(s.columns):
        h.update(col.encode())
        for v in s[col]:
            if isinstance(v, (bytes, bytearray)):
                h.update(bytes(v))
            elif isinstance(v, (list, tuple, np.ndarray)):
                h.update(repr([int(x) for x in v]).encode())
            else:
                h.update(repr(v).encode())
            h.update(b"\x1f")
    for a, b in sorted(zip(succ["segment_id"], succ["next_segment_id"])):
        h.update(f"{a}>{b}\n".encode())
    return h.hexdigest()


def independent_ways(seg: pd.DataFrame) -> list[int]:
    """Ways whose deletion from the OSM file must change no other segment's id.

    A way qualifies when it is exactly one junction-to-junction edge (pair) of its own, both its
    end junctions keep at least three other neighbours (so they stay junctions and no two edges
    merge), and the junction graph stays connected without it (the largest component keeps
    every other edge). The id rule promises that deleting such a way changes only its own ids.

    Parameters
    ----------
    seg : pandas.DataFrame
        ``osm_way_id, osm_way_ids, from_node, to_node`` of table ``segments``.

    Returns
    -------
    list of int
        Way ids, sorted.
    """
    g = nx.MultiGraph()
    edges = seg.drop_duplicates(["osm_way_id", "from_node", "to_node"])
    for way, u, v in zip(edges["osm_way_id"], edges["from_node"], edges["to_node"]):
        g.add_edge(min(u, v), max(u, v), way=int(way))
    in_other = {int(w) for ws, own in zip(seg["osm_way_ids"], seg["osm_way_id"]) for w in ws if w != own}
    out = []
    for way, rows in seg[seg["osm_way_ids"].map(len) == 1].groupby("osm_way_id"):
        ends = set(rows["from_node"]) | set(rows["to_node"])
        if int(way) in in_other or len(ends) != 2 or any(len(set(g.neighbors(n))) < 4 for n in ends):
            continue
        h = g.copy()
        h.remove_edges_from([(u, v, k) for u, v, k, d in g.edges(keys=True, data=True) if d["way"] == way])
        if nx.number_connected_components(h) == 1:
            out.append(int(way))
    return sorted(out)
