"""osmnx's drivable graph on arrays: ``graph_from_xml(simplify=True, retain_all=False)`` without networkx.

osmnx builds a networkx MultiDiGraph edge by edge and simplifies it with per-node Python
calls; on a 300k-arc map that is minutes. This module reproduces the same graph with numpy and
scipy.sparse, step for step (osmnx 2.1 ``graph._add_paths``, ``truncate.largest_component``,
``simplification.simplify_graph``):

1. every drivable way gives the edges between its consecutive distinct nodes; ``oneway`` in
   ``yes|true|1|-1|reverse|T|F`` or ``junction=roundabout`` makes it one-way (``-1|reverse|T``
   reversed), any other way also gets the reverse twin of each edge;
2. only the largest weakly connected component is kept (a tie goes to the component with the
   smallest node id: osmnx takes the first in node order, which is id order in sorted files);
3. a node is an *endpoint* unless it has exactly two distinct neighbours and degree 2 or 4
   (no self-loop, in- and out-degree > 0); each chain from an endpoint through non-endpoints
   becomes one edge over the nodes' coordinates, taking the attributes of the first edge
   between each node pair (osmnx: the first key), merged as osmnx merges them;
4. components left without any endpoint (rings) are dropped.

The result is an :class:`~pipeline.network.edges.EdgeTable`; ``tests/test_network_fast.py``
checks that it yields the same segments and successors as osmnx's graph.
"""

from __future__ import annotations

from itertools import chain

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from pipeline.geometry import osmnx_great_circle_m
from pipeline.network.edges import EdgeTable

#: osmnx 2.1 ``_add_paths``: ``oneway`` values meaning one-way, and those meaning reversed.
ONEWAY_VALUES = frozenset({"yes", "true", "1", "-1", "reverse", "T", "F"})
REVERSED_VALUES = frozenset({"-1", "reverse", "T"})


def drive_edges(ways, way_tags, node_lonlat) -> EdgeTable:
    """The simplified drivable graph of some ways.

    Parameters
    ----------
    ways : list of (int, list of int)
        Way id and node refs, in file order (every ref present in ``node_lonlat``).
    way_tags : dict
        Way id -> tags.
    node_lonlat : dict
        Node id -> (lon, lat).

    Returns
    -------
    EdgeTable
        Empty (no edges) when the ways hold no edge.
    """
    nodes = np.array(sorted(node_lonlat), dtype=np.int64)
    lonlat = np.array([node_lonlat[n] for n in nodes.tolist()], dtype=float).reshape(-1, 2)
    eu, ev, ew = _way_edges(ways, way_tags, nodes)
    keep_node = _largest_component(eu, ev, len(nodes))
    keep = keep_node[eu]
    eu, ev, ew = eu[keep], ev[keep], ew[keep]
    wid = np.array([w for w, _ in ways], dtype=np.int64)
    oneway = np.array([_one_way(way_tags[w])[0] for w, _ in ways], dtype=bool)
    names = [way_tags[w].get("name") for w, _ in ways]
    highways = [way_tags[w].get("highway") for w, _ in ways]
    gc = osmnx_great_circle_m(lonlat[eu], lonlat[ev])

    is_end = _endpoints(eu, ev, len(nodes))
    paths = _paths(eu, ev, is_end)
    # Attributes of the first edge between each node pair (edges are in insertion order).
    key = eu * len(nodes) + ev
    ukey, first = np.unique(key, return_index=True)
    removed = np.zeros(len(nodes), dtype=bool)
    for p in paths:
        removed[p[1:-1]] = True

    rows_u, rows_v, coords, wlists, ones, hws, nms, lens = [], [], [], [], [], [], [], []
    for i in np.flatnonzero(~removed[eu] & ~removed[ev]).tolist():
        w = int(ew[i])
        rows_u.append(eu[i]), rows_v.append(ev[i]), coords.append((eu[i], ev[i]))
        wlists.append([int(wid[w])]), ones.append(bool(oneway[w])), hws.append(highways[w]), nms.append(names[w])
        lens.append(float(gc[i]))
    for p in paths:
        if removed[p[0]] or removed[p[-1]]:
            continue
        steps = first[np.searchsorted(ukey, np.asarray(p[:-1]) * len(nodes) + np.asarray(p[1:]))]
        w = ew[steps].tolist()
        rows_u.append(p[0]), rows_v.append(p[-1]), coords.append(p)
        wlists.append(sorted({int(wid[k]) for k in w}))
        # osmnx keeps one value when all merged edges agree, else a list (truthy, never empty).
        ones.append(bool(oneway[w].any()))
        hws.append(_merged([highways[k] for k in w]))
        nms.append(_merged([names[k] for k in w]))
        lens.append(sum(gc[steps].tolist()))
    if not rows_u:
        return _table(nodes, lonlat, [], [], [], [], [], [], [], [], np.zeros(0, dtype=bool))
    ru, rv = np.asarray(rows_u, dtype=np.int64), np.asarray(rows_v, dtype=np.int64)
    alive = ~removed & keep_node
    ring = _rings(ru, rv, alive, len(nodes))
    alive &= ~ring
    sel = [k for k in range(len(ru)) if not ring[ru[k]]]
    return _table(nodes, lonlat, [rows_u[k] for k in sel], [rows_v[k] for k in sel], [coords[k] for k in sel],
                  [wlists[k] for k in sel], [ones[k] for k in sel], [hws[k] for k in sel], [nms[k] for k in sel],
                  [lens[k] for k in sel], alive)


def _one_way(tags) -> tuple[bool, bool]:
    """(one-way, reversed) as osmnx's ``_is_path_one_way`` / ``_is_path_reversed`` decide."""
    ow = tags.get("oneway")
    one = ow in ONEWAY_VALUES or tags.get("junction") == "roundabout"
    return one, one and ow in REVERSED_VALUES


def _way_edges(ways, way_tags, nodes):
    """Directed edges (compact node indices, way index) in osmnx's insertion order.

    Way by way: its edges in node order (reversed for ``oneway=-1``), then, unless one-way,
    the same edges turned around.
    """
    lens = np.fromiter((len(r) for _, r in ways), dtype=np.int64, count=len(ways))
    flat = np.fromiter(chain.from_iterable(r for _, r in ways), dtype=np.int64, count=int(lens.sum()))
    idx = np.searchsorted(nodes, flat)
    wi = np.repeat(np.arange(len(ways)), lens)
    flags = np.array([_one_way(way_tags[w]) for w, _ in ways], dtype=bool).reshape(-1, 2)
    one, rev = flags[:, 0], flags[:, 1]
    keep = np.r_[True, (idx[1:] != idx[:-1]) | (wi[1:] != wi[:-1])]  # osmnx drops repeated nodes
    idx, wi = idx[keep], wi[keep]
    pos = np.arange(len(idx))
    idx = idx[np.lexsort((np.where(rev[wi], -pos, pos), wi))]
    same = wi[1:] == wi[:-1]
    fu, fv, fw = idx[:-1][same], idx[1:][same], wi[:-1][same]
    two = ~one[fw]
    k = np.arange(len(fu))
    u, v, w = np.concatenate([fu, fv[two]]), np.concatenate([fv, fu[two]]), np.concatenate([fw, fw[two]])
    back = np.concatenate([np.zeros(len(fu), dtype=np.int8), np.ones(int(two.sum()), dtype=np.int8)])
    order = np.lexsort((np.concatenate([k, k[two]]), back, w))
    return u[order], v[order], w[order]


def _largest_component(eu, ev, n) -> np.ndarray:
    """Nodes of the largest weakly connected component (ties: the one holding the smallest id)."""
    if n == 0:
        return np.zeros(0, dtype=bool)
    g = coo_matrix((np.ones(len(eu)), (eu, ev)), shape=(n, n))
    _, labels = connected_components(g, directed=True, connection="weak")
    size = np.bincount(labels)
    best = labels[np.flatnonzero(size[labels] == size.max())[0]]
    return labels == best


def _endpoints(eu, ev, n) -> np.ndarray:
    """osmnx's ``_is_endpoint`` for every node at once (nodes without edges come out True)."""
    indeg = np.bincount(ev, minlength=n)
    outdeg = np.bincount(eu, minlength=n)
    loop = np.zeros(n, dtype=bool)
    loop[eu[eu == ev]] = True
    pair = np.unique(np.concatenate([eu * n + ev, ev * n + eu]))
    neighbours = np.bincount(pair // n, minlength=n)
    d = indeg + outdeg
    return loop | (outdeg == 0) | (indeg == 0) | ~((neighbours == 2) & ((d == 2) | (d == 4)))


def _paths(eu, ev, is_end) -> list[list[int]]:
    """osmnx's ``_get_paths_to_simplify``/``_build_path``, on integer successor lists."""
    n = len(is_end)
    pair = np.unique(eu * n + ev)
    src, dst = pair // n, pair % n
    start = np.searchsorted(src, np.arange(n + 1))
    succ = dst.tolist()
    start = start.tolist()
    end = is_end.tolist()
    out = []
    for e in np.flatnonzero(is_end & (np.diff(start) > 0)).tolist():
        for s in succ[start[e]:start[e + 1]]:
            if end[s]:
                continue
            path, seen = [e, s], {e, s}
            for nxt in succ[start[s]:start[s + 1]]:
                if nxt in seen:
                    continue
                path.append(nxt), seen.add(nxt)
                cur = nxt
                while not end[cur]:
                    cands = [m for m in succ[start[cur]:start[cur + 1]] if m not in seen]
                    if len(cands) == 1:
                        cur = cands[0]
                        path.append(cur), seen.add(cur)
                    elif not cands:
                        if e in succ[start[cur]:start[cur + 1]]:
                            path.append(e)
                        break
                    else:  # osmnx raises here; a non-endpoint has at most one way on
                        raise RuntimeError(f"impossible simplify pattern near node index {cur}")
                break
            out.append(path)
    return out


def _merged(values):
    """osmnx's merged tag, then :func:`~pipeline.network.edges.first_value`: the smallest present value."""
    present = {v for v in values if v is not None}
    return min(str(v) for v in present) if present else None


def _rings(ru, rv, alive, n) -> np.ndarray:
    """Nodes of components (of the simplified graph) without any endpoint: osmnx's ``_remove_rings``."""
    g = coo_matrix((np.ones(len(ru)), (ru, rv)), shape=(n, n))
    _, labels = connected_components(g, directed=True, connection="weak")
    has_end = np.zeros(labels.max() + 1, dtype=bool)
    ends = _endpoints(ru, rv, n) & alive
    has_end[labels[ends]] = True
    return alive & ~has_end[labels]


def _table(nodes, lonlat, us, vs, coords, wlists, ones, hws, nms, lens, alive) -> EdgeTable:
    counts = [len(c) for c in coords]
    flat = np.fromiter((k for c in coords for k in c), dtype=np.int64, count=sum(counts))
    center = lonlat[alive].mean(axis=0) if alive.any() else np.array([0.0, 0.0])
    return EdgeTable(
        u=nodes[np.asarray(us, dtype=np.int64)], v=nodes[np.asarray(vs, dtype=np.int64)],
        coord_start=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
        lon=lonlat[flat, 0], lat=lonlat[flat, 1], ways=wlists, oneway=np.asarray(ones, dtype=bool),
        highway=hws, name=nms, osmnx_length_m=np.asarray(lens, dtype=float),
        center=(float(center[0]), float(center[1])),
    )
