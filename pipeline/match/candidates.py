"""Candidate road positions for each fix: segments within a radius, nearest first.

One STRtree query for the whole trace (shapely 2 is vectorised), then the projection point's
offset along each segment (``line_locate_point``) and the distance to it, all as arrays. Only
the ``k`` nearest segments of each fix are kept: beyond that the emission term makes them
irrelevant and they would only cost transition work.
"""

from __future__ import annotations

import numpy as np
import shapely

from pipeline.match.compact import MatchNetwork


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
    pts = shapely.points(xy)
    pi, si = net.tree.query(pts, predicate="dwithin", distance=radius)
    lines = net.lines[si]
    d = shapely.distance(lines, pts[pi])
    # Sort by fix, then distance, then segment index (a deterministic tie-break: twins of a
    # two-way road lie at exactly the same distance).
    order = np.lexsort((si, d, pi))
    pi, si, d, lines = pi[order], si[order], d[order], lines[order]
    counts = np.bincount(pi, minlength=m)
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    rank = np.arange(len(pi)) - np.repeat(start, counts)
    keep = rank < k
    pi, si, d, lines = pi[keep], si[keep], d[keep], lines[keep]
    # Offsets are rescaled to ``length_m`` (geodesic) so that they add up with routed lengths.
    geo_len = shapely.length(lines)
    off = shapely.line_locate_point(lines, pts[pi])
    off = np.where(geo_len > 0, off / np.maximum(geo_len, 1e-9), 0.0) * net.length[si]
    off = np.minimum(np.maximum(off, 0.0), net.length[si])
    ptr = np.zeros(m + 1, np.int64)
    ptr[1:] = np.cumsum(np.bincount(pi, minlength=m))
    return ptr, si.astype(np.int32), off.astype(np.float64), d.astype(np.float64)
