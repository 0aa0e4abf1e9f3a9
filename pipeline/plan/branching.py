"""Hour-dependent branch probabilities of the policy's trie.

A driver's destinations change over the day (to work in the morning, elsewhere after it), so
P(child | node) may be read per hour: each training trip counts at the hours near its own
(a circular Gaussian kernel of width ``kernel_h`` hours), and the hour's counts are shrunk
towards the all-day probabilities by ``prior`` pseudo-trips, so that an hour few trips saw
keeps the all-day branching:

    P_h(n | p) = (C_h(n) + prior · P(n | p)) / (C_h(p) + prior),

with C_h(n) the kernel-weighted count of the trips through node n at hour h (C_h of the root:
all trips). ``kernel_h = None`` is the all-day trie.

**Pooled branching** (``context_k``): the trie keys a node by the whole prefix since ignition,
so trips that differ only where they started (one more segment at home, a matcher variant of the
first segment) or in one short connector split the same driving into parallel subtrees, each
with a fraction of the counts. With ``context_k = k`` the branch counts of a node are those of
every node whose path ends with the same k segments (the same last k segments driven: the same
place and direction), P(child with segment s | node) = Σ C(child(m, s)) / Σ C(m) over that group,
renormalised over the continuations the node's own subtree has (the others' mass goes to the
trip ending there: no value). ``context_k = None``: each node's own counts.
"""

from __future__ import annotations

import numpy as np

from pipeline.plan.knowledge import HOURS


def kernel(kernel_h: float) -> np.ndarray:
    """(24, 24) weights K[h, h'] of a trip at hour h' for hour h (circular distance, peak 1)."""
    h = np.arange(HOURS)
    d = np.abs(h[:, None] - h[None, :])
    d = np.minimum(d, HOURS - d)
    return np.exp(-0.5 * (d / float(kernel_h)) ** 2)


def pooled(trie, cnt: np.ndarray, context_k: int | None) -> tuple[np.ndarray, np.ndarray]:
    """P(n | parent(n)) from node counts ``cnt`` ((N,) or (N, H)), pooled over the nodes whose
    paths end with the same ``context_k`` segments (None: each node's own counts; root
    children: share of all trips), and the count each P was divided by (the trips seen there)."""
    cnt = np.asarray(cnt, float)
    par = np.asarray(trie.parent, dtype=np.int64)
    n = len(par)
    root = par < 0
    if context_k is None:
        base = np.where(root.reshape((-1,) + (1,) * (cnt.ndim - 1)), cnt[root].sum(axis=0), cnt[np.maximum(par, 0)])
        return np.divide(cnt, base, out=np.zeros_like(cnt), where=base > 0), base
    if context_k < 1:
        raise ValueError(f"context_k {context_k} must be >= 1 (or None)")
    key: list = [None] * n  # the node's last context_k segments (a parent comes before its children)
    for i in range(n):
        p = par[i]
        key[i] = (trie.seg[i],) if p < 0 else (key[p] + (trie.seg[i],))[-context_k:]
    group = {}  # a node's key -> nodes sharing it (root children: their own group, keyed by depth 1)
    for i in range(n):
        group.setdefault((bool(root[i]), key[i]), []).append(i)
    gid = {g: j for j, g in enumerate(group)}
    node_g = np.array([gid[(bool(root[i]), key[i])] for i in range(n)])
    zero = np.zeros_like(cnt[0])
    g_total = np.zeros((len(gid),) + cnt.shape[1:])
    np.add.at(g_total, node_g, cnt)
    # continuation counts of a parent group: (parent group, segment) -> summed over its nodes' children
    cont: dict = {}
    every: dict = {}  # parent group -> all its continuations
    for i in range(n):
        pg = -1 if root[i] else int(node_g[par[i]])
        kk = (pg, trie.seg[i])
        cont[kk] = cont.get(kk, zero) + cnt[i]
        every[pg] = every.get(pg, zero) + cnt[i]
    kids: list[list[int]] = [[] for _ in range(n + 1)]
    for i in range(n):
        kids[par[i] if par[i] >= 0 else n].append(i)
    out, seen = np.zeros_like(cnt), np.zeros_like(cnt)
    for p in range(-1, n):
        ch = kids[p if p >= 0 else n]
        if not ch:
            continue
        pg = -1 if p < 0 else int(node_g[p])
        num = np.array([cont[(pg, trie.seg[c])] for c in ch])
        if p < 0:
            den = num.sum(axis=0)  # every trip starts with a root child
        else:
            ends = np.maximum(g_total[pg] - every[pg], 0.0)  # the group's trips ending there
            den = num.sum(axis=0) + ends
        out[ch] = np.divide(num, den, out=np.zeros_like(num), where=den > 0)
        seen[ch] = den
    return out, seen


def hourly_prob(trie, routes, hours: dict, kernel_h: float, prior: float, context_k: int | None = None) -> np.ndarray:
    """P_h(n | parent(n)) for every hour: (24, N).

    Parameters
    ----------
    trie : pipeline.plan.policy.Trie
        Built from ``routes``.
    routes : iterable of (route_id, segments, count)
    hours : dict
        Segments (tuple) -> 24 trip counts by UTC departure hour (summing to the route's count);
        a route without one counts at every hour alike.
    kernel_h : float
        Kernel width (hours), > 0.
    prior : float
        Pseudo-trips of the all-day probabilities, >= 0.
    context_k : int, optional
        Pool the counts over nodes with the same last ``context_k`` segments (:func:`pooled`).
    """
    if kernel_h <= 0 or prior < 0:
        raise ValueError(f"hour kernel {kernel_h} must be > 0 and prior {prior} >= 0")
    n = len(trie.seg)
    K = kernel(kernel_h)
    cnt = np.zeros((n, HOURS))
    for _, segs, c in routes:
        if c <= 0 or not segs:
            continue
        by_hour = np.asarray(hours.get(tuple(segs), np.full(HOURS, c / HOURS)), float)
        w = K @ by_hour  # this route's weight at each hour
        node = -1
        for s in segs:
            node = trie.child[(node, s)]
            cnt[node] += w
    all_day, _ = pooled(trie, trie.count, context_k)
    # P_h = (C_h(n) + prior·P(n|p)) / (C_h(p) + prior), C_h pooled alike
    hour, base = pooled(trie, cnt, context_k)
    return ((hour * base + prior * all_day[:, None]) / np.maximum(base + prior, 1e-12)).T
