"""Newson & Krumm (2009) hidden Markov model and its Viterbi decoding in log space.

* Emission: Gaussian on the fix-to-road distance, ``log p = -0.5 (d / sigma)^2``.
* Transition: exponential on ``|route distance - straight distance|``,
  ``log p = -|d_route - d_gc| / beta``.
* sigma from the data: ``1.4826 * median`` of the nearest-candidate distances (the MAD estimator
  N&K used; the along-road error does not show in a distance-to-road, so this is the
  cross-track sigma). beta from the data: ``median |d_route - d_gc| / ln 2`` over the decoded
  transitions of a first pass (N&K's estimator, with the first pass standing in for truth).

Why numba for Viterbi: the work per step is small (k x k pairs, k <= 10) but there are many
steps, each needing a few bounded Dijkstra calls. A numpy formulation would vectorise the k x k
max-plus but still pay Python overhead per step (~20 µs), more than the whole step costs
compiled; numba runs the step loop, the routing and the cache without leaving machine code.

Outliers and breakage (Valhalla Meili's idea): a fix that cannot be linked to the previous
one (a jump longer than ``breakage_m`` or faster than ``max_speed_mps``, or no candidate pair
with a route within the bound) is skipped as an outlier, up to ``max_skip`` in a row; then, or
at a time gap, the current piece ends and a new one starts, instead of failing the trip.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from pipeline.match.routing import cache_get, cache_put, dijkstra

INF = np.inf


@nb.njit(cache=True)
def collapse_stationary(x, y, radius):
    """Map each fix to the last kept fix; a fix within ``radius`` of it is not kept.

    Returns ``rep`` (index into the kept fixes for every fix) and the kept fix indices.
    """
    m = len(x)
    rep = np.empty(m, np.int64)
    keep = np.empty(m, np.int64)
    nk = 0
    lx = 0.0
    ly = 0.0
    for i in range(m):
        if nk == 0 or math.hypot(x[i] - lx, y[i] - ly) > radius:
            keep[nk] = i
            nk += 1
            lx = x[i]
            ly = y[i]
        rep[i] = nk - 1
    return rep, keep[:nk]


@nb.njit(cache=True)
def _link(a0, a1, b0, b1, dgc, bound, beta, reverse_tol, cseg, coff, score, back, rdist, stay,
          targets, targets_d, length, succ_ptr, succ_idx, rev, uturn_pen, dist, pred, seen, done, tmark,
          stamp, heap_d, heap_v, cache):
    """Best transitions from layer ``a0:a1`` into layer ``b0:b1``; True if any exists."""
    nt = min(b1 - b0, len(targets))
    for j in range(nt):
        targets[j] = cseg[b0 + j]
    dd = targets_d  # D(sa -> sb) of the current source, looked up once per pair
    # No beam pruning: with a small beta (0.5 m on 1 Hz data) the true path can trail a wrong
    # one by > 100 nats for a while (Kubicka track 16 lost 7 % precision with a 100-nat beam).
    for a in range(a0, a1):
        if score[a] == -INF:
            continue
        sa = cseg[a]
        rem = length[sa] - coff[a]
        lim = bound - rem
        if lim >= 0.0:
            # A search is needed when a target is neither on the same segment ahead nor cached.
            need = False
            for b in range(b0, b1):
                sb = cseg[b]
                if sb == sa and coff[b] >= coff[a] - reverse_tol:
                    dd[b - b0] = INF  # never used: staying ahead needs no route
                    continue
                hit, v = cache_get(cache, sa, sb, lim)
                if not hit:
                    need = True
                    break
                dd[b - b0] = v
            if need:
                stamp[0] += 1
                st = stamp[0]
                dijkstra(sa, lim, targets[:nt], length, succ_ptr, succ_idx, rev, uturn_pen,
                         dist, pred, seen, done, tmark, st, heap_d, heap_v)
                for j in range(nt):
                    t = targets[j]
                    v = dist[t] if done[t] == st else INF
                    cache_put(cache, sa, t, v, lim)
                    dd[j] = v
                for j in range(nt, b1 - b0):
                    dd[j] = INF  # beyond the target buffer: never searched
        for b in range(b0, b1):
            sb = cseg[b]
            if sb == sa:
                # Staying on the segment; a step back beyond the tolerance is paid for, which
                # keeps slow, noisy driving linked without inventing a loop around the block.
                back_m = max(coff[a] - coff[b] - reverse_tol, 0.0)
                r = max(coff[b] - coff[a], 0.0)
                v = score[a] - (abs(r - dgc) + back_m) / beta
                if v > score[b]:
                    score[b] = v
                    back[b] = a
                    rdist[b] = r
                    stay[b] = True
                if back_m == 0.0:
                    continue
            if lim < 0.0:
                continue
            d = dd[b - b0]
            if d == INF:
                continue
            r = rem + d + coff[b]
            if r > bound:
                continue
            v = score[a] - abs(r - dgc) / beta
            if v > score[b]:
                score[b] = v
                back[b] = a
                rdist[b] = r
                stay[b] = False
    for b in range(b0, b1):
        if score[b] > -INF:
            return True
    return False


@nb.njit(cache=True)
def viterbi(ptr, cseg, coff, cdist, fx, fy, ft, sigma, beta, bound_factor, bound_slack,
            max_speed, max_gap_s, breakage_m, reverse_tol, max_skip,
            length, succ_ptr, succ_idx, rev, uturn_pen, dist, pred, seen, done, tmark, stamp,
            heap_d, heap_v, cache):
    """Decode the most likely candidate per fix; every fix must have >= 1 candidate.

    A fix that cannot be linked to the last linked one (an outlier) is skipped, up to
    ``max_skip`` in a row; after that, or at a time gap, a new piece starts right after the
    last linked fix.

    Returns
    -------
    choice : int64 array (P,)
        Chosen candidate of each fix, -1 for skipped fixes.
    start : bool array (P,)
        True where a piece starts.
    score : float64 array (C,)
        Viterbi log score of each candidate.
    rdist : float64 array (C,)
        Route distance of the best transition into each candidate (for beta estimation).
    stay : bool array (C,)
        The best transition into the candidate stays on the same segment (no route).
    """
    P = len(ptr) - 1
    C = ptr[P]
    score = np.full(C, -INF)
    back = np.full(C, -1, np.int64)
    rdist = np.full(C, np.nan)
    stay = np.zeros(C, np.bool_)
    clay = np.empty(C, np.int64)
    for p in range(P):
        clay[ptr[p]:ptr[p + 1]] = p
    emis = -0.5 * (cdist / sigma) ** 2
    score[ptr[0]:ptr[1]] = emis[ptr[0]:ptr[1]]
    width = 1
    for p in range(P):
        width = max(width, ptr[p + 1] - ptr[p])
    targets = np.empty(min(width, 64), np.int32)
    targets_d = np.empty(width)
    prev = 0
    q = 1
    while q < P:
        a0, a1, b0, b1 = ptr[prev], ptr[prev + 1], ptr[q], ptr[q + 1]
        dt = ft[q] - ft[prev]
        linked = False
        if dt <= max_gap_s:
            dgc = math.hypot(fx[q] - fx[prev], fy[q] - fy[prev])
            if dgc <= breakage_m and dgc <= max_speed * max(dt, 1.0) + bound_slack:
                linked = _link(a0, a1, b0, b1, dgc, dgc * bound_factor + bound_slack, beta,
                               reverse_tol, cseg, coff, score, back, rdist, stay, targets, targets_d,
                               length, succ_ptr, succ_idx, rev, uturn_pen, dist, pred, seen,
                               done, tmark, stamp, heap_d, heap_v, cache)
        if linked:
            for b in range(b0, b1):
                if score[b] > -INF:
                    score[b] += emis[b]
            prev = q
            q += 1
        elif dt <= max_gap_s and q - prev < max_skip and q + 1 < P:
            q += 1  # skip q as an outlier, try the next fix
        else:
            s = prev + 1  # break: a new piece starts right after the last linked fix
            for c in range(ptr[s], ptr[s + 1]):
                score[c] = emis[c]
                back[c] = -1
            prev = s
            q = s + 1
    choice = np.full(P, -1, np.int64)
    start = np.zeros(P, np.bool_)
    p = P - 1
    while p >= 0:
        best = ptr[p]
        for c in range(ptr[p], ptr[p + 1]):
            if score[c] > score[best]:
                best = c
        if score[best] == -INF:
            p -= 1
            continue
        c = best
        while True:
            choice[clay[c]] = c
            if back[c] == -1:
                start[clay[c]] = True
                break
            c = back[c]
        p = clay[c] - 1
    return choice, start, score, rdist, stay


@nb.njit(cache=True)
def estimate_sigma(nearest, lo=2.0, hi=40.0):
    """N&K's robust sigma: ``1.4826 * median`` of the nearest-road distances, clipped."""
    if len(nearest) == 0:
        return lo
    return min(max(1.4826 * np.median(nearest), lo), hi)


@nb.njit(cache=True)
def estimate_beta(residuals, lo=0.5, hi=50.0):
    """N&K's beta: ``median |d_route - d_gc| / ln 2``, clipped."""
    residuals = residuals[np.isfinite(residuals)]
    if len(residuals) == 0:
        return lo
    return min(max(np.median(residuals) / math.log(2.0), lo), hi)
