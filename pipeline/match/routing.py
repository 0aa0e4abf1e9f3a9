"""Bounded shortest paths on the segment graph, with a fixed-size distance cache.

Why no precomputed table (FMM's UBODT): it grows with the network and the bound (hundreds of MB
for a city at a useful delta) and must be rebuilt whenever the network changes. The transitions
of an HMM only ever ask for short routes between nearby candidates, so a Dijkstra that

* starts at the *end* of the source segment and walks ``segment_successors`` (which already
  honour oneways and forbid U-turns except at dead ends),
* stops as soon as every target segment of the next fix is settled, and
* never goes beyond the bound (straight-line distance x factor + slack),

settles a handful of segments per call. Its answers go into a direct-mapped cache of fixed size
(``cache_bits``; 2^16 slots = 2 MB): consecutive fixes mostly ask the same (source, target)
pairs, so most transitions are cache hits; collisions simply overwrite, so memory never grows.
:meth:`Router.path` (single route queries from Python) keeps its answers in a bounded LRU;
the matcher's own route rebuild is compiled (:mod:`pipeline.match.times`).

The kernels are compiled with numba (``cache=True`` keeps the machine code on disk, so workers
and later runs do not recompile): a Python heap would cost ~1 µs per push, and the Viterbi loop
calls these per candidate pair.

Distances: ``D(s -> t)`` is the length driven from the end of ``s`` to the start of ``t``
(0 when ``t`` follows ``s`` directly). A U-turn onto the reverse twin (allowed at dead ends)
costs an extra ``uturn_penalty_m`` so that the matcher does not invent turnarounds.
"""

from __future__ import annotations

from collections import OrderedDict

import numba as nb
import numpy as np

from pipeline.match.compact import MatchNetwork

INF = np.inf


@nb.njit(cache=True, inline="always")
def _push(heap_d, heap_v, size, d, v):
    i = size
    heap_d[i] = d
    heap_v[i] = v
    while i > 0:
        parent = (i - 1) >> 1
        if heap_d[parent] <= heap_d[i]:
            break
        heap_d[parent], heap_d[i] = heap_d[i], heap_d[parent]
        heap_v[parent], heap_v[i] = heap_v[i], heap_v[parent]
        i = parent
    return size + 1


@nb.njit(cache=True, inline="always")
def _pop(heap_d, heap_v, size):
    d = heap_d[0]
    v = heap_v[0]
    size -= 1
    heap_d[0] = heap_d[size]
    heap_v[0] = heap_v[size]
    i = 0
    while True:
        left = 2 * i + 1
        if left >= size:
            break
        c = left
        if left + 1 < size and heap_d[left + 1] < heap_d[left]:
            c = left + 1
        if heap_d[i] <= heap_d[c]:
            break
        heap_d[c], heap_d[i] = heap_d[i], heap_d[c]
        heap_v[c], heap_v[i] = heap_v[i], heap_v[c]
        i = c
    return d, v, size


@nb.njit(cache=True)
def dijkstra(src, limit, targets, length, succ_ptr, succ_idx, rev, uturn_pen,
             dist, pred, seen, done, tmark, stamp, heap_d, heap_v):
    """Bounded single-source search from the end of ``src``; stops when all targets settle.

    After the call, ``done[t] == stamp`` means ``dist[t]`` is the exact ``D(src -> t)``;
    any other target is farther than ``limit``. ``pred`` holds the search tree.
    """
    remaining = 0
    for t in targets:
        if tmark[t] != stamp:
            tmark[t] = stamp
            remaining += 1
    size = 0
    for e in range(succ_ptr[src], succ_ptr[src + 1]):
        v = succ_idx[e]
        c = uturn_pen if v == rev[src] else 0.0
        if c <= limit and (seen[v] != stamp or c < dist[v]):
            seen[v] = stamp
            dist[v] = c
            pred[v] = src
            size = _push(heap_d, heap_v, size, c, v)
    while size > 0:
        d, u, size = _pop(heap_d, heap_v, size)
        if done[u] == stamp:
            continue
        done[u] = stamp
        if tmark[u] == stamp:
            remaining -= 1
            if remaining == 0:
                break
        base = d + length[u]
        if base > limit:
            continue
        for e in range(succ_ptr[u], succ_ptr[u + 1]):
            v = succ_idx[e]
            c = base + (uturn_pen if v == rev[u] else 0.0)
            if c <= limit and done[v] != stamp and (seen[v] != stamp or c < dist[v]):
                seen[v] = stamp
                dist[v] = c
                pred[v] = u
                size = _push(heap_d, heap_v, size, c, v)


@nb.njit(cache=True, inline="always")
def _slot(s, t, mask):
    h = (np.uint64(s) * np.uint64(0x9E3779B97F4A7C15)) ^ (np.uint64(t) * np.uint64(0xC2B2AE3D27D4EB4F))
    return np.int64((h >> np.uint64(17)) & np.uint64(mask))


@nb.njit(cache=True)
def cache_get(cache, s, t, limit):
    """Cached ``D(s -> t)``: (True, value) when known for this ``limit``, else (False, 0)."""
    i = _slot(s, t, len(cache) - 1)
    if cache[i, 0] == s and cache[i, 1] == t:
        v = cache[i, 2]
        if v < INF or cache[i, 3] >= limit:
            return True, v
    return False, 0.0


@nb.njit(cache=True)
def cache_put(cache, s, t, value, limit):
    """Store ``D(s -> t)`` (``inf`` meaning "farther than ``limit``")."""
    i = _slot(s, t, len(cache) - 1)
    cache[i, 0] = s
    cache[i, 1] = t
    cache[i, 2] = value
    cache[i, 3] = limit


class Router:
    """Reusable search state and caches for one network (one per process, not thread-safe).

    Parameters
    ----------
    net : MatchNetwork
    uturn_penalty_m : float
        Extra cost of a U-turn onto the reverse twin.
    cache_bits : int
        The distance cache has ``2**cache_bits`` slots (32 bytes each).
    path_cache : int
        Entries of the route LRU.
    """

    def __init__(self, net: MatchNetwork, uturn_penalty_m: float = 500.0, cache_bits: int = 16,
                 path_cache: int = 20000):
        n = net.n
        self.net = net
        self.uturn_penalty_m = float(uturn_penalty_m)
        self.dist = np.full(n, INF)
        self.pred = np.full(n, -1, np.int32)
        self.seen = np.zeros(n, np.int64)
        self.done = np.zeros(n, np.int64)
        self.tmark = np.zeros(n, np.int64)
        cap = len(net.succ_idx) + n + 16
        self.heap_d = np.zeros(cap)
        self.heap_v = np.zeros(cap, np.int32)
        # stamp[0] is the search counter, kept in an array so numba kernels can advance it.
        self.stamp = np.zeros(1, np.int64)
        # One row per slot, (source, target, distance, limit): a lookup touches one cache line
        # (four parallel arrays cost four misses, the Viterbi loop's main cost when warm).
        self.cache = np.zeros((1 << cache_bits, 4))
        self.cache[:, 0] = -1.0
        self._paths: OrderedDict = OrderedDict()
        self._path_cache = path_cache

    def kernel_args(self):
        """The arrays the Viterbi kernel needs, in its argument order."""
        n = self.net
        return (n.length, n.succ_ptr, n.succ_idx, n.rev, self.uturn_penalty_m,
                self.dist, self.pred, self.seen, self.done, self.tmark, self.stamp,
                self.heap_d, self.heap_v, self.cache)

    def distance(self, src: int, dst: int, limit: float = 5000.0) -> float:
        """``D(src -> dst)`` in metres (``inf`` beyond ``limit``)."""
        self._search(src, dst, limit)
        return float(self.dist[dst]) if self.done[dst] == self.stamp[0] else INF

    def path(self, src: int, dst: int, limit: float = 5000.0) -> tuple[int, ...] | None:
        """Segments strictly between ``src`` and ``dst`` on the shortest route, or None.

        Results are kept in an LRU of bounded size (routes repeat: habitual trips).
        """
        key = (src, dst)
        hit = self._paths.get(key)
        if hit is not None and (hit[1] is not None or hit[0] >= limit):
            self._paths.move_to_end(key)
            return hit[1]
        self._search(src, dst, limit)
        res: tuple[int, ...] | None
        if self.done[dst] != self.stamp[0]:
            res = None
        else:
            out = []
            v = int(self.pred[dst])
            while v != src:
                out.append(v)
                v = int(self.pred[v])
            res = tuple(reversed(out))
        self._paths[key] = (limit, res)
        if len(self._paths) > self._path_cache:
            self._paths.popitem(last=False)
        return res

    def _search(self, src: int, dst: int, limit: float) -> None:
        self.stamp[0] += 1
        n = self.net
        dijkstra(np.int32(src), float(limit), np.array([dst], np.int32), n.length, n.succ_ptr,
                 n.succ_idx, n.rev, self.uturn_penalty_m, self.dist, self.pred, self.seen,
                 self.done, self.tmark, self.stamp[0], self.heap_d, self.heap_v)
