"""Hour-dependent branch probabilities of the policy's trie.

A driver's destinations change over the day (to work in the morning, elsewhere after it), so
P(child | node) may be read per hour: each training trip counts at the hours near its own
(a circular Gaussian kernel of width ``kernel_h`` hours), and the hour's counts are shrunk
towards the all-day probabilities by ``prior`` pseudo-trips, so that an hour few trips saw
keeps the all-day branching:

    P_h(n | p) = (C_h(n) + prior · P(n | p)) / (C_h(p) + prior),

with C_h(n) the kernel-weighted count of the trips through node n at hour h (C_h of the root:
all trips). ``kernel_h = None`` (the default of :func:`pipeline.plan.policy.build_policy`) is
the all-day trie.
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


def hourly_prob(trie, routes, hours: dict, kernel_h: float, prior: float) -> np.ndarray:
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
    all_day = trie.prob()
    par = np.asarray(trie.parent)
    root = par < 0
    base = np.where(root[:, None], cnt[root].sum(axis=0)[None, :], cnt[np.maximum(par, 0)])
    return ((cnt + prior * all_day[:, None]) / np.maximum(base + prior, 1e-12)).T
