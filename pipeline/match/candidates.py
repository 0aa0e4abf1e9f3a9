"""Candidate road positions for each fix: segments within a radius, nearest first.

One STRtree envelope query for the whole trace (shapely 2 is vectorised), then, per (fix,
segment) pair, the projection onto the segment's polyline: distance and offset from the start
in one pass over the vertices, compiled with numba (GEOS ``distance`` + ``line_locate_point``
walk the line twice and pay a call per pair). Only the ``k`` nearest segments of each fix
are kept: beyond that the emission term makes them irrelevant and they would only cost
transition work.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np
import shapely

from pipeline.match.compact import MatchNetwork


@nb.njit(cache=True)
def project(pi, si, px, py, xy, geom_ptr):
    """Distance from fix ``pi[j]`` to segment ``si[j]`` and the offset (along the polyline,
    in geometry metres) of the nearest point, for every pair ``j``."""
    n = len(pi)
    dist = np.empty(n)
    off = np.empty(n)
    for j in range(n):
        x, y = px[pi[j]], py[pi[j]]
        s = si[j]
        best = np.inf
        best_off = 0.0
        along = 0.0
        for v in range(geom_ptr[s], geom_ptr[s + 1] - 1):
            ax, ay = xy[v, 0], xy[v, 1]
            dx, dy = xy[v + 1, 0] - ax, xy[v + 1, 1] - ay
            seg2 = dx * dx + dy * dy
            u = 0.0
            if seg2 > 0.0:
                u = min(max(((x - ax) * dx + (y - ay) * dy) / seg2, 0.0), 1.0)
            qx, qy = ax + u * dx - x, ay + u * dy - y
            d = math.sqrt(qx * qx + qy * qy)
            seg_len = math.sqrt(seg2)
            if d < best:
                best = d
                best_off = along + u * seg_len
            along += seg_len
        dist[j] = best
        off[j] = best_off
    return dist, off


def find_candidates(net: MatchNetwork, xy: np.ndarray, radius: float, k: int):
    """Candidates of every fix.

    Parameters
    ----------
    net : MatchNetwork
        The network (its STRtree is built on first use).
    xy : numpy.ndarray, shape (m, 2)
        Fixes in the network's metric CRS.
    radius : float
        Search radius in metres.
    k : int
        Keep at most ``k`` candidates per fix (nearest first).

    Returns
    -------
    ptr : numpy.ndarray of int64, shape (m + 1,)
        Fix ``p`` owns candidates ``ptr[p]:ptr[p + 1]`` (possibly none).
    seg : numpy.ndarray of int32
        Segment index of each candidate.
    off : numpy.ndarray of float64
        Offset of the projection point from the segment's start (m).
    dist : numpy.ndarray of float64
        Distance from the fix to the projection point (m).
    """
    m = len(xy)
    if m == 0:
        return np.zeros(1, np.int64), np.zeros(0, np.int32), np.zeros(0), np.zeros(0)
    # Envelope-only query (cheap), then the exact projection of every hit and the radius filter.
    boxes = shapely.box(xy[:, 0] - radius, xy[:, 1] - radius, xy[:, 0] + radius, xy[:, 1] + radius)
    pi, si = net.tree.query(boxes)
    d, off = project(pi, si, np.ascontiguousarray(xy[:, 0]), np.ascontiguousarray(xy[:, 1]), net.xy,
                     net.geom_ptr)
    near = d <= radius
    pi, si, d, off = pi[near], si[near], d[near], off[near]
    # Sort by fix, then distance, then segment index (a deterministic tie-break: twins of a
    # two-way road lie at exactly the same distance).
    order = np.lexsort((si, d, pi))
    pi, si, d, off = pi[order], si[order], d[order], off[order]
    counts = np.bincount(pi, minlength=m)
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    rank = np.arange(len(pi)) - np.repeat(start, counts)
    keep = rank < k
    pi, si, d, off = pi[keep], si[keep], d[keep], off[keep]
    # Offsets are rescaled to ``length_m`` (geodesic) so that they add up with routed lengths.
    geo_len = net.geom_length[si]
    off = np.where(geo_len > 0, off / np.maximum(geo_len, 1e-9), 0.0) * net.length[si]
    off = np.minimum(np.maximum(off, 0.0), net.length[si])
    ptr = np.zeros(m + 1, np.int64)
    ptr[1:] = np.cumsum(np.bincount(pi, minlength=m))
    return ptr, si.astype(np.int32), off.astype(np.float64), d.astype(np.float64)
