"""Candidate road positions for each fix: segments within a radius, nearest first.

A uniform grid over the segments' polyline pieces (built once per network, a few MB) and one
compiled pass over the fixes: for each fix the grid cells its search box touches, the exact
projection onto each piece listed there (distance, and offset from the segment's start), the
least per segment and an insertion into the fix's ``k`` best. No per-pair arrays, no global sort and no
Python per fix: the STRtree query + numpy filtering + lexsort this replaces cost 4 µs a fix, more
than the Viterbi decoding. Only the ``k`` nearest segments of each fix are kept: beyond that the
emission term makes them irrelevant and they would only cost transition work.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

#: Grid cell side (m): about a search radius, so a query touches ~3 x 3 cells.
CELL_M = 50.0
#: Most cells in a grid (the cell grows for very large networks; 8 bytes a cell).
MAX_CELLS = 1 << 22


@nb.njit(cache=True)
def _edges(xy, geom_ptr, x0, y0, cell, nx, ny):
    """Per polyline piece ``v -> v + 1``: its segment, the along-offset of ``v`` and every
    (cell, piece) pair of the cells its bounding box touches."""
    n = len(geom_ptr) - 1
    edge_seg = np.full(len(xy), -1, np.int32)
    along = np.zeros(len(xy))
    for s in range(n):
        a = 0.0
        for v in range(geom_ptr[s], geom_ptr[s + 1] - 1):
            edge_seg[v] = s
            along[v] = a
            dx, dy = xy[v + 1, 0] - xy[v, 0], xy[v + 1, 1] - xy[v, 1]
            a += math.sqrt(dx * dx + dy * dy)  # same sums, in the same order, as a walk
    total = 0
    for pas in range(2):
        if pas == 1:
            cells = np.empty(total, np.int64)
            edges = np.empty(total, np.int64)
        k = 0
        for v in range(len(xy)):
            if edge_seg[v] < 0:
                continue
            w = v + 1
            i0 = int((min(xy[v, 0], xy[w, 0]) - x0) / cell)
            i1 = int((max(xy[v, 0], xy[w, 0]) - x0) / cell)
            j0 = int((min(xy[v, 1], xy[w, 1]) - y0) / cell)
            j1 = int((max(xy[v, 1], xy[w, 1]) - y0) / cell)
            for j in range(max(j0, 0), min(j1, ny - 1) + 1):
                for i in range(max(i0, 0), min(i1, nx - 1) + 1):
                    if pas == 1:
                        cells[k] = j * nx + i
                        edges[k] = v
                    k += 1
        total = k
    return edge_seg, along, cells, edges


class Grid:
    """Uniform grid over a network's polyline pieces: ``cell_ptr`` (CSR) into ``cell_edge``.

    A piece is listed in every cell its bounding box touches, so every piece passing within
    ``r`` of a point is listed in a cell of the point's ``2r``-box: a query finds exactly the
    segments within the radius, and only the pieces near the fix are measured (a long, curvy
    segment is not walked end to end for every fix near it).

    Parameters
    ----------
    xy, geom_ptr : numpy.ndarray
        The network's vertices and per-segment vertex ranges (:class:`MatchNetwork`).
    """

    def __init__(self, xy: np.ndarray, geom_ptr: np.ndarray):
        lo = xy.min(axis=0) if len(xy) else np.zeros(2)
        hi = xy.max(axis=0) if len(xy) else np.ones(2)
        span = np.maximum(hi - lo, 1.0)
        cell = max(CELL_M, float(np.sqrt(span[0] * span[1] / MAX_CELLS)))
        self.x0, self.y0, self.cell = float(lo[0]), float(lo[1]), cell
        self.nx, self.ny = int(span[0] // cell) + 1, int(span[1] // cell) + 1
        self.edge_seg, self.along, cells, edges = _edges(xy, geom_ptr, self.x0, self.y0, cell, self.nx,
                                                         self.ny)
        order = np.argsort(cells * max(len(xy), 1) + edges, kind="stable")  # by cell, then piece
        self.cell_edge = edges[order].astype(np.int32)
        self.cell_ptr = np.zeros(self.nx * self.ny + 1, np.int64)
        np.cumsum(np.bincount(cells, minlength=self.nx * self.ny), out=self.cell_ptr[1:])
        # Search scratch (one per process, like the Router's; not thread-safe): per piece and
        # per segment the stamp of the fix that last looked at it, per segment the best
        # (distance, piece, offset) so far, and the segments met for the current fix.
        n = len(geom_ptr) - 1
        self.emark = np.zeros(len(xy), np.int64)
        self.smark = np.zeros(n, np.int64)
        self.s_dist = np.zeros(n)
        self.s_edge = np.zeros(n, np.int64)
        self.s_off = np.zeros(n)
        self.met = np.zeros(n, np.int64)
        self.stamp = np.zeros(1, np.int64)

    def kernel_args(self) -> tuple:
        """The arrays :func:`candidates_kernel` needs after the network's, in its order."""
        return (self.x0, self.y0, self.cell, self.nx, self.ny, self.cell_ptr, self.cell_edge,
                self.edge_seg, self.along, self.emark, self.smark, self.s_dist, self.s_edge,
                self.s_off, self.met, self.stamp)

    @property
    def nbytes(self) -> int:
        """Memory held by the grid and its scratch."""
        return sum(a.nbytes for a in self.kernel_args()[5:])


@nb.njit(cache=True)
def candidates_kernel(px, py, radius, k, xy, geom_len, length, x0, y0, cell, nx, ny, cell_ptr,
                      cell_edge, edge_seg, along, emark, smark, s_dist, s_edge, s_off, met, stamp):
    """Up to ``k`` segments within ``radius`` of every fix, sorted by (distance, index).

    A segment's distance is the least over its pieces (the first piece on a tie, as a walk
    along it would find), its offset that of the nearest point on that piece. The marks
    compare with a stamp that advances per fix, so the scratch never needs clearing.
    """
    m = len(px)
    k = max(k, 1)
    ptr = np.zeros(m + 1, np.int64)
    seg = np.empty(m * k, np.int32)
    off = np.empty(m * k)
    dist = np.empty(m * k)
    bd = np.empty(k)
    bs = np.empty(k, np.int32)
    bo = np.empty(k)
    c = 0
    for p in range(m):
        x, y = px[p], py[p]
        stamp[0] += 1
        st = stamp[0]
        if not (math.isfinite(x) and math.isfinite(y)):
            ptr[p + 1] = c
            continue
        i0 = max(int(math.floor((x - radius - x0) / cell)), 0)
        i1 = min(int(math.floor((x + radius - x0) / cell)), nx - 1)
        j0 = max(int(math.floor((y - radius - y0) / cell)), 0)
        j1 = min(int(math.floor((y + radius - y0) / cell)), ny - 1)
        n_met = 0
        for j in range(j0, j1 + 1):
            for i in range(i0, i1 + 1):
                q = j * nx + i
                for e in range(cell_ptr[q], cell_ptr[q + 1]):
                    v = cell_edge[e]
                    if emark[v] == st:
                        continue
                    emark[v] = st
                    ax, ay = xy[v, 0], xy[v, 1]
                    dx, dy = xy[v + 1, 0] - ax, xy[v + 1, 1] - ay
                    seg2 = dx * dx + dy * dy
                    u = 0.0
                    if seg2 > 0.0:
                        u = min(max(((x - ax) * dx + (y - ay) * dy) / seg2, 0.0), 1.0)
                    qx, qy = ax + u * dx - x, ay + u * dy - y
                    d = math.sqrt(qx * qx + qy * qy)
                    s = edge_seg[v]
                    if smark[s] != st:
                        smark[s] = st
                        met[n_met] = s
                        n_met += 1
                    elif not (d < s_dist[s] or (d == s_dist[s] and v < s_edge[s])):
                        continue
                    s_dist[s] = d
                    s_edge[s] = v
                    s_off[s] = along[v] + u * math.sqrt(seg2)
        nb_ = 0
        for h in range(n_met):
            s = met[h]
            d = s_dist[s]
            if d > radius:
                continue
            if nb_ == k and (d > bd[k - 1] or (d == bd[k - 1] and s > bs[k - 1])):
                continue
            # Insertion into the sorted k best (ties: lower segment index first).
            r = nb_ if nb_ < k else k - 1
            while r > 0 and (bd[r - 1] > d or (bd[r - 1] == d and bs[r - 1] > s)):
                bd[r], bs[r], bo[r] = bd[r - 1], bs[r - 1], bo[r - 1]
                r -= 1
            bd[r], bs[r], bo[r] = d, s, s_off[s]
            if nb_ < k:
                nb_ += 1
        for r in range(nb_):
            s = bs[r]
            g = geom_len[s]
            o = (bo[r] / max(g, 1e-9) if g > 0 else 0.0) * length[s]
            seg[c] = s
            off[c] = min(max(o, 0.0), length[s])
            dist[c] = bd[r]
            c += 1
        ptr[p + 1] = c
    return ptr, seg[:c].copy(), off[:c].copy(), dist[:c].copy()


def find_candidates(net, xy: np.ndarray, radius: float, k: int):
    """Candidates of every fix.

    Parameters
    ----------
    net : MatchNetwork
        The network (its grid is built on first use).
    xy : numpy.ndarray, shape (m, 2)
        Fixes in the network's metric CRS.
    radius : float
        Search radius in metres.
    k : int
        Keep at most ``k`` candidates per fix (nearest first; equal distances: lower index).

    Returns
    -------
    ptr : numpy.ndarray of int64, shape (m + 1,)
        Fix ``p`` owns candidates ``ptr[p]:ptr[p + 1]`` (possibly none).
    seg : numpy.ndarray of int32
        Segment index of each candidate.
    off : numpy.ndarray of float64
        Offset of the projection point from the segment's start, rescaled to ``length_m``
        (geodesic) so that it adds up with routed lengths (m).
    dist : numpy.ndarray of float64
        Distance from the fix to the projection point (m).
    """
    g = net.grid
    xy = np.asarray(xy, np.float64)
    return candidates_kernel(np.ascontiguousarray(xy[:, 0]), np.ascontiguousarray(xy[:, 1]),
                             float(radius), int(k), net.xy, net.geom_length, net.length, *g.kernel_args())
