"""One trip end to end in compiled code: collapse, candidates, sigma, Viterbi, beta, routes, rows.

Why one kernel: per trip the matcher used to make ~100 small numpy calls and five numba calls
between the compiled parts (radius cut, residuals, piece assembly), ~250 µs of interpreter
overhead a trip, i.e. 5 µs a fix at 5 s sampling, more than the decoding itself. Here the
whole chain runs without leaving machine code; Python only projects the fixes before and
turns the row arrays into the result after (:class:`pipeline.match.matcher.HmmMatcher`).

The steps and their order are exactly those of N&K as the matcher documents them: collapse
stationary fixes; candidates within the sigma search radius; MAD sigma from the nearest-road
distances (unless given); cut to ``max(35, 5 sigma)``; Viterbi with beta0; N&K beta from the
decoded residuals and a second decoding when it differs clearly; route and times per piece.
"""

from __future__ import annotations

import hashlib
import math
from pathlib import Path

import numba as nb
import numpy as np

#: Modules whose compiled kernels call each other (numba caches each function's machine code
#: with its callees' inlined, but checks only its own file's time stamp).
KERNEL_MODULES = ("candidates", "hmm", "routing", "times", "trip")


def drop_stale_kernel_caches() -> bool:
    """Delete numba's on-disk caches of :data:`KERNEL_MODULES` when any of their sources changed.

    Without this, editing e.g. ``hmm.viterbi`` would leave :func:`match_kernel` (cached from
    ``trip.py``, whose time stamp did not change) running the old Viterbi. Returns True when
    caches were dropped (the next call recompiles, ~30 s once).
    """
    here = Path(__file__).resolve().parent
    cache = here / "__pycache__"
    try:
        digest = hashlib.sha256(b"".join((here / f"{m}.py").read_bytes() for m in KERNEL_MODULES)).hexdigest()
        stamp = cache / "kernels.sha256"
        if stamp.exists() and stamp.read_text() == digest:
            return False
        for f in cache.glob("*.nb[ic]"):
            if f.name.split(".", 1)[0] in KERNEL_MODULES:
                f.unlink(missing_ok=True)
        cache.mkdir(exist_ok=True)
        stamp.write_text(digest)
        return True
    except OSError:  # read-only install: numba falls back to its user cache; nothing to do here
        return False


drop_stale_kernel_caches()

from pipeline.match.candidates import candidates_kernel
from pipeline.match.hmm import collapse_stationary, estimate_beta, estimate_sigma, viterbi
from pipeline.match.times import piece_rows

#: Status codes of :func:`match_kernel`.
OK, NO_CANDIDATES = 0, 1


@nb.njit(cache=True)
def _within(ptr, cseg, coff, cdist, radius):
    """Keep the candidates within ``radius`` (they are sorted nearest first per fix)."""
    P = len(ptr) - 1
    nptr = np.zeros(P + 1, np.int64)
    keep = cdist <= radius
    for p in range(P):
        c = 0
        for j in range(ptr[p], ptr[p + 1]):
            c += keep[j]
        nptr[p + 1] = nptr[p] + c
    return nptr, cseg[keep], coff[keep], cdist[keep]


@nb.njit(cache=True)
def _residuals(choice, start, rdist, fx, fy):
    """|d_route - d_gc| of the decoded transitions (inside pieces, skipped fixes left out)."""
    used = np.flatnonzero(choice >= 0)
    out = np.empty(max(len(used) - 1, 0))
    n = 0
    for i in range(1, len(used)):
        b = used[i]
        if start[b]:
            continue
        a = used[i - 1]
        dgc = np.hypot(fx[b] - fx[a], fy[b] - fy[a])
        out[n] = abs(rdist[choice[b]] - dgc)
        n += 1
    return out[:n]


@nb.njit(cache=True)
def match_kernel(x, y, t, sigma, collapse_m, radius_m, beta_m, reverse_tol_m, k, beta0,
                 min_beta_samples, sigma_search_m, bound_factor, bound_slack, max_speed, max_gap_s,
                 breakage_m, max_skip, route_limit, gargs, rargs):
    """Match one trip's metric fixes ``x, y`` at times ``t``.

    ``sigma``, ``collapse_m``, ``radius_m``, ``beta_m``, ``reverse_tol_m``: NaN = estimated /
    derived as in :class:`~pipeline.constructs.match.MatchParams`. ``gargs``: the arguments of
    :func:`~pipeline.match.candidates.candidates_kernel` after the radius and ``k`` (network
    and grid); ``rargs``: :meth:`~pipeline.match.routing.Router.kernel_args`.

    Returns
    -------
    code : int
        :data:`OK` or :data:`NO_CANDIDATES` (no road within ``radius`` of any fix).
    sigma, beta, radius : float
        The values used.
    rows : tuple of arrays
        ``(segment, t_enter, t_exit, piece, fraction, n_fixes)`` per driven segment.
    n_pieces, n_matched, n_skipped : int
        Pieces, original fixes in pieces, outlier fixes skipped.
    mean_dist, mean_like : float
        Mean fix-to-road distance and mean ``exp(-0.5 (d / sigma)^2)`` over the kept fixes
        in pieces (for the quality score).
    """
    n = len(t)
    if not math.isnan(collapse_m):
        collapse = collapse_m
    elif not math.isnan(sigma) and sigma != 0.0:
        collapse = min(sigma, 10.0)
    else:
        collapse = 5.0  # no sigma yet: a parked receiver's wander
    rep, keep = collapse_stationary(x, y, collapse)
    nk = len(keep)
    last = np.empty(nk, np.int64)
    last[:-1] = keep[1:] - 1
    last[-1] = n - 1
    kx = x[keep]
    ky = y[keep]
    if math.isnan(sigma):
        # One search serves both: the nearest-road distances give sigma (N&K's MAD), then the
        # candidates are cut to the radius that sigma implies.
        ptr, cseg, coff, cdist = candidates_kernel(kx, ky, sigma_search_m, k, *gargs)
        near = np.empty(nk)
        nn = 0
        for p in range(nk):
            if ptr[p + 1] > ptr[p]:
                near[nn] = cdist[ptr[p]]
                nn += 1
        sigma = estimate_sigma(near[:nn])
        searched = True
    else:
        ptr, cseg, coff, cdist = np.zeros(1, np.int64), np.zeros(0, np.int32), np.zeros(0), np.zeros(0)
        searched = False
    radius = radius_m if not math.isnan(radius_m) else max(35.0, 5.0 * sigma)
    if not searched or radius > sigma_search_m:
        ptr, cseg, coff, cdist = candidates_kernel(kx, ky, radius, k, *gargs)
    elif radius < sigma_search_m:
        ptr, cseg, coff, cdist = _within(ptr, cseg, coff, cdist, radius)
    rtol = reverse_tol_m if not math.isnan(reverse_tol_m) else min(2.0 * sigma, 30.0)
    counts = ptr[1:] - ptr[:-1]
    kf = np.flatnonzero(counts > 0)
    e_seg = np.zeros(0, np.int64)
    e_f = np.zeros(0)
    if len(kf) == 0:
        return (NO_CANDIDATES, sigma, np.nan, radius, (e_seg, e_f, e_f, e_seg, e_f, e_seg),
                0, 0, 0, np.nan, 0.0)
    # Fixes without candidates drop out of the HMM (their neighbours are linked directly).
    ptr_k = np.zeros(len(kf) + 1, np.int64)
    ptr_k[1:] = np.cumsum(counts[kf])
    fx = kx[kf]
    fy = ky[kf]
    ft = t[keep[kf]]
    beta = beta_m if not math.isnan(beta_m) else beta0
    choice, start, _, rdist, stay = viterbi(ptr_k, cseg, coff, cdist, fx, fy, ft, sigma, beta,
                                            bound_factor, bound_slack, max_speed, max_gap_s,
                                            breakage_m, rtol, max_skip, *rargs)
    if math.isnan(beta_m):
        resid = _residuals(choice, start, rdist, fx, fy)
        est = beta
        if len(resid) >= min_beta_samples:
            est = estimate_beta(resid)
        # Accuracy is flat in beta within a factor ~2 (1 s: beta 2 and 4 score the same), so
        # a second decoding is worth it only for a clearly different estimate.
        if abs(est - beta) > 0.5 * beta:
            beta = est
            choice, start, _, rdist, stay = viterbi(ptr_k, cseg, coff, cdist, fx, fy, ft, sigma, beta,
                                                    bound_factor, bound_slack, max_speed, max_gap_s,
                                                    breakage_m, rtol, max_skip, *rargs)
    # Pieces -> driven segments.
    n_rep = np.bincount(rep, minlength=nk)
    used = np.flatnonzero(choice >= 0)  # skipped outliers are not part of any piece
    starts = np.flatnonzero(start[used])
    o_seg, o_te, o_tx, o_piece, o_fr, o_cnt = [e_seg], [e_f], [e_f], [e_seg], [e_f], [e_seg]
    d_parts = [e_f]
    piece = 0
    matched = 0
    for i in range(len(starts)):
        s = starts[i]
        e = starts[i + 1] if i + 1 < len(starts) else len(used)
        if e - s < 2:
            continue
        c = choice[used[s:e]]
        kidx = kf[used[s:e]]
        nf = n_rep[kidx]
        p, te, tx, fr, cnt = piece_rows(cseg[c].astype(np.int64), coff[c], t[keep[kidx]], t[last[kidx]],
                                        nf, stay[c], route_limit, *rargs[:13])
        o_seg.append(p)
        o_te.append(te)
        o_tx.append(tx)
        o_piece.append(np.full(len(p), piece, np.int64))
        o_fr.append(fr)
        o_cnt.append(cnt)
        d_parts.append(cdist[c])
        matched += nf.sum()
        piece += 1
    rows = (_cat_i(o_seg), _cat_f(o_te), _cat_f(o_tx), _cat_i(o_piece), _cat_f(o_fr), _cat_i(o_cnt))
    # Quality inputs: mean fix-to-road distance and mean emission likelihood ratio of the
    # kept fixes in pieces (here: a dozen numpy calls on small arrays cost ~25 µs a trip).
    d = _cat_f(d_parts)
    d_sum = 0.0
    like = 0.0
    for i in range(len(d)):
        d_sum += d[i]
        like += math.exp(-0.5 * (d[i] / sigma) ** 2)
    nd = max(len(d), 1)
    return OK, sigma, beta, radius, rows, piece, matched, int((choice < 0).sum()), d_sum / nd, like / nd


@nb.njit(cache=True)
def _cat_i(parts):
    n = 0
    for a in parts:
        n += len(a)
    out = np.empty(n, np.int64)
    i = 0
    for a in parts:
        out[i:i + len(a)] = a
        i += len(a)
    return out


@nb.njit(cache=True)
def _cat_f(parts):
    n = 0
    for a in parts:
        n += len(a)
    out = np.empty(n)
    i = 0
    for a in parts:
        out[i:i + len(a)] = a
        i += len(a)
    return out
