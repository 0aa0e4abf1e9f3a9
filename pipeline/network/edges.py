"""The simplified drivable graph as arrays: what segmenting needs from it, whoever built it.

Both graph builders hand :func:`pipeline.network.segments.segment_edges` an :class:`EdgeTable`:
the array builder (:mod:`pipeline.network.fastgraph`, the default) and osmnx itself
(:func:`edges_from_graph`, kept to check the first against and as a benchmark peer).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class EdgeTable:
    """Directed junction-to-junction edges of the simplified graph, one row each.

    Attributes
    ----------
    u, v : numpy.ndarray of int64
        OSM node ids of the edge's junctions.
    coord_start : numpy.ndarray of int64
        ``len(u) + 1`` offsets into ``lon``/``lat``: edge ``i``'s polyline (WGS84, both
        junctions included) is ``lon[coord_start[i]:coord_start[i + 1]]``.
    lon, lat : numpy.ndarray of float64
        Polyline vertices of all edges, concatenated.
    ways : list of list of int
        Sorted distinct OSM way ids each edge runs along (osmnx's ``osmid``).
    oneway : numpy.ndarray of bool
        osmnx's ``oneway`` (True when any merged way is one-way).
    highway, name : list
        osmnx's aggregated tag as one value (the smallest of differing values, None when absent);
        used only when the representative way lacks the tag.
    osmnx_length_m : numpy.ndarray of float64
        osmnx's ``length`` (haversine on a 6 371 009 m sphere, summed along merged edges).
    center : (float, float)
        Mean longitude and latitude of the graph's nodes (picks the UTM zone).
    """

    u: np.ndarray
    v: np.ndarray
    coord_start: np.ndarray
    lon: np.ndarray
    lat: np.ndarray
    ways: list
    oneway: np.ndarray
    highway: list
    name: list
    osmnx_length_m: np.ndarray
    center: tuple[float, float]

    def __len__(self) -> int:
        return len(self.u)


def first_value(value):
    """osmnx turns differing attributes of merged ways into lists; keep a stable single value."""
    if isinstance(value, (list, tuple, set)):
        vals = sorted(str(v) for v in value if v is not None)
        return vals[0] if vals else None
    return value


def _way_ids(osmid) -> list[int]:
    ids = osmid if isinstance(osmid, (list, tuple, set)) else [osmid]
    return sorted({int(i) for i in ids})


def edges_from_graph(G) -> EdgeTable:
    """The :class:`EdgeTable` of an osmnx graph (simplified, WGS84).

    Parameters
    ----------
    G : networkx.MultiDiGraph
        From ``osmnx.graph_from_xml(..., simplify=True)``: node attrs ``x``/``y``, edge attrs
        ``osmid``, ``oneway``, ``length``, optional ``geometry``, ``highway``, ``name``.
    """
    nodes = G.nodes
    us, vs, lons, lats, counts, ways, oneway, highway, name, length = ([] for _ in range(10))
    for u, v, d in G.edges(data=True):
        g = d.get("geometry")
        if g is not None:
            xy = np.asarray(g.coords)
            lons.append(xy[:, 0])
            lats.append(xy[:, 1])
        else:
            lons.append(np.array([nodes[u]["x"], nodes[v]["x"]]))
            lats.append(np.array([nodes[u]["y"], nodes[v]["y"]]))
        counts.append(len(lons[-1]))
        us.append(u)
        vs.append(v)
        ways.append(_way_ids(d["osmid"]))
        oneway.append(bool(d.get("oneway", False)))
        highway.append(first_value(d.get("highway")))
        name.append(first_value(d.get("name")))
        length.append(float(d.get("length", 0.0)))
    xs = [d["x"] for _, d in G.nodes(data=True)]
    ys = [d["y"] for _, d in G.nodes(data=True)]
    return EdgeTable(
        u=np.asarray(us, dtype=np.int64), v=np.asarray(vs, dtype=np.int64),
        coord_start=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
        lon=np.concatenate(lons), lat=np.concatenate(lats), ways=ways,
        oneway=np.asarray(oneway, dtype=bool), highway=highway, name=name,
        osmnx_length_m=np.asarray(length, dtype=float), center=(float(np.mean(xs)), float(np.mean(ys))),
    )
