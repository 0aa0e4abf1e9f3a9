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
import math
from collections import defaultdict

import networkx as nx
import numpy as np
import pandas as pd
import shapely
from shapely.geometry import LineString
from shapely.ops import substring

#: Coordinates are compared at 1e-7 degree (~1 cm), the precision of OSM itself.
_COORD_DECIMALS = 7


def utm_epsg(lon: float, lat: float) -> str:
    """EPSG code (``"EPSG:326zz"`` north / ``"EPSG:327zz"`` south) of the UTM zone of a point."""
    zone = int(math.floor((lon + 180.0) / 6.0)) % 60 + 1
    return f"EPSG:{32600 + zone if lat >= 0 else 32700 + zone}"


def _transformers(crs: str):
    from pyproj import Transformer

    fwd = Transformer.from_crs("EPSG:4326", crs, always_xy=True)
    inv = Transformer.from_crs(crs, "EPSG:4326", always_xy=True)
    return fwd, inv


def _apply(transformer, geoms):
    return shapely.transform(geoms, lambda xy: np.column_stack(transformer.transform(xy[:, 0], xy[:, 1])))


def _way_ids(osmid) -> list[int]:
    ids = osmid if isinstance(osmid, (list, tuple, set)) else [osmid]
    return sorted({int(i) for i in ids})


def _first(value):
    """osmnx turns differing attributes of merged ways into lists; keep a stable single value."""
    if isinstance(value, (list, tuple, set)):
        vals = sorted(str(v) for v in value if v is not None)
        return vals[0] if vals else None
    return value


def segment_graph_edges(G: nx.MultiDiGraph, max_segment_m: float, way_tags: dict[int, dict] | None = None):
    """Cut every edge of ``G`` into equal parts and build the successor relation.

    Parameters
    ----------
    G : networkx.MultiDiGraph
        osmnx graph (simplified, WGS84, node attrs ``x``/``y``, edge attrs ``osmid``, ...).
    max_segment_m : float
        Largest allowed segment length in metres (> 0).
    way_tags : dict, optional
        OSM way id -> tags; ``highway``/``name`` are taken from the edge's representative way
        (the smallest id) when given, else from osmnx's aggregated attributes.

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
    xs = [d["x"] for _, d in G.nodes(data=True)]
    ys = [d["y"] for _, d in G.nodes(data=True)]
    crs = utm_epsg(float(np.mean(xs)), float(np.mean(ys)))
    fwd, inv = _transformers(crs)

    edges = list(G.edges(keys=True, data=True))
    geoms_ll = np.array(
        [
            d.get("geometry") or LineString([(G.nodes[u]["x"], G.nodes[u]["y"]), (G.nodes[v]["x"], G.nodes[v]["y"])])
            for u, v, _, d in edges
        ],
        dtype=object,
    )
    geoms_m = _apply(fwd, geoms_ll)
    lengths = shapely.length(geoms_m)
    # The graph's own total, measured on the WGS84 ellipsoid. (osmnx's ``length`` attribute is a
    # haversine on a sphere of radius 6 371 009 m, which reads ~0.2 % short at 53-60 deg N; it is
    # reported beside it as ``osmnx_length_m``.)
    from pyproj import Geod

    geod = Geod(ellps="WGS84")
    graph_length_m = float(sum(geod.geometry_length(g) for g in geoms_ll))
    osmnx_length_m = float(sum(float(d.get("length", 0.0)) for _, _, _, d in edges))

    # Edge identities: (way, u, v) plus a coordinate hash where that triple repeats.
    coords_keys = [tuple(map(tuple, np.round(shapely.get_coordinates(g), _COORD_DECIMALS))) for g in geoms_ll]
    ways = [_way_ids(d["osmid"]) for _, _, _, d in edges]
    base = [f"{w[0]}:{u}-{v}" for w, (u, v, _, _) in zip(ways, edges)]
    counts = defaultdict(int)
    for b in base:
        counts[b] += 1
    edge_ids = [
        b if counts[b] == 1 else f"{b}~{hashlib.sha1(repr(ck).encode()).hexdigest()[:8]}"
        for b, ck in zip(base, coords_keys)
    ]
    if len(set(edge_ids)) != len(edge_ids):  # identical geometry twice: osmnx keeps true duplicates apart by key
        seen = defaultdict(int)
        fixed = []
        for eid in edge_ids:
            fixed.append(eid if seen[eid] == 0 else f"{eid}~{seen[eid]}")
            seen[eid] += 1
        edge_ids = fixed

    # Reverse twin of each edge: the edge over the same ways with the reversed coordinates.
    by_shape = {(tuple(w), ck): i for i, (w, ck) in enumerate(zip(ways, coords_keys))}
    twin = [by_shape.get((tuple(w), ck[::-1])) for w, ck in zip(ways, coords_keys)]
    twin = [t if t is not None and t != i else None for i, t in enumerate(twin)]

    n_parts = np.maximum(1, np.ceil(lengths / max_segment_m - 1e-12)).astype(int)
    rows = []
    pieces_m = []
    for i, (u, v, _k, d) in enumerate(edges):
        n, L, g = int(n_parts[i]), float(lengths[i]), geoms_m[i]
        w = ways[i][0]
        tags = way_tags.get(w, {})
        highway = tags.get("highway") or _first(d.get("highway"))
        name = tags.get("name") or _first(d.get("name"))
        for p in range(n):
            a, b = L * p / n, L * (p + 1) / n
            pieces_m.append(substring(g, a, b) if n > 1 else g)
            rows.append(
                (
                    f"{edge_ids[i]}:{p}", w, int(u), int(v), p, n, highway, name, bool(d.get("oneway", False)),
                    None if twin[i] is None or n_parts[twin[i]] != n else f"{edge_ids[twin[i]]}:{n - 1 - p}",
                    ways[i], a, L, i,
                )
            )
    seg = pd.DataFrame(
        rows,
        columns=[
            "segment_id", "osm_way_id", "from_node", "to_node", "part", "n_parts", "highway", "name",
            "oneway", "reverse_segment_id", "osm_way_ids", "edge_offset_m", "edge_length_m", "_edge",
        ],
    )
    pieces_m = np.array(pieces_m, dtype=object)
    seg["length_m"] = shapely.length(pieces_m)
    seg["geometry"] = shapely.to_wkb(_apply(inv, pieces_m))

    successors = _successors(G, edges, edge_ids, twin, n_parts)
    return seg.drop(columns="_edge"), successors, crs, graph_length_m, osmnx_length_m


def _successors(G, edges, edge_ids, twin, n_parts) -> pd.DataFrame:
    """Which segment may follow which.

    Inside an edge, part ``p`` is followed by ``p + 1``. The last part of edge ``u -> v`` is
    followed by the first part of every edge leaving ``v`` except its reverse twin; the twin
    (a U-turn) is allowed only when it is the one way out of ``v`` (a dead end).
    """
    index = {(u, v, k): i for i, (u, v, k, _) in enumerate(edges)}
    out: list[tuple[str, str]] = []
    for i, (u, v, _k, _d) in enumerate(edges):
        n = int(n_parts[i])
        for p in range(n - 1):
            out.append((f"{edge_ids[i]}:{p}", f"{edge_ids[i]}:{p + 1}"))
        nxt = [index[(v, w, k2)] for _, w, k2 in G.out_edges(v, keys=True)]
        without_uturn = [j for j in nxt if j != twin[i]]
        for j in without_uturn or nxt:
            out.append((f"{edge_ids[i]}:{n - 1}", f"{edge_ids[j]}:0"))
    return pd.DataFrame(out, columns=["segment_id", "next_segment_id"]).drop_duplicates(ignore_index=True)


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
