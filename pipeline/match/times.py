"""From decoded fixes to driven segments: the route, enter/exit times, fix counts, fractions.

Times are interpolated linearly in distance along the matched route between the fixes
(each kept fix is on the route at its candidate's offset from the time of its first to the
time of its last collapsed fix, so a stop stays a stop). The route between consecutive fixes
is rebuilt by the same bounded search as the transitions, compiled (a Python loop over the
fixes cost more than the whole Viterbi decoding).
"""

from __future__ import annotations

import numba as nb
import numpy as np

from pipeline.match.routing import dijkstra


@nb.njit(cache=True)
def _route(seg, off, stay, limit, length, succ_ptr, succ_idx, rev, uturn_pen, dist, pred, seen,
           done, tmark, stamp, heap_d, heap_v):
    """Segments driven through the decoded fixes, each fix's route index and position."""
    path = [np.int64(seg[0])]
    starts = [0.0]
    m = len(seg)
    cum = np.empty(m)
    pidx = np.empty(m, np.int64)
    cum[0] = off[0]
    pidx[0] = 0
    target = np.empty(1, np.int32)
    mids = []
    for k in range(1, m):
        sa, sb = seg[k - 1], seg[k]
        if not stay[k]:
            stamp[0] += 1
            st = stamp[0]
            target[0] = sb
            dijkstra(sa, limit, target, length, succ_ptr, succ_idx, rev, uturn_pen, dist, pred, seen,
                     done, tmark, st, heap_d, heap_v)
            mids.clear()
            if done[sb] == st:  # always, after Viterbi linked them; else jump honestly
                v = pred[sb]
                while v != sa:
                    mids.append(np.int64(v))
                    v = pred[v]
            for j in range(len(mids) - 1, -2, -1):
                s = mids[j] if j >= 0 else np.int64(sb)
                starts.append(starts[-1] + length[path[-1]])
                path.append(s)
        cum[k] = max(cum[k - 1], starts[-1] + off[k])
        pidx[k] = len(path) - 1
    p = np.empty(len(path), np.int64)
    sa_ = np.empty(len(path))
    for j in range(len(path)):
        p[j] = path[j]
        sa_[j] = starts[j]
    return p, sa_, cum, pidx


@nb.njit(cache=True)
def piece_rows(seg, off, t_first, t_last, n_fix, stay, limit, length, succ_ptr, succ_idx, rev,
               uturn_pen, dist, pred, seen, done, tmark, stamp, heap_d, heap_v):
    """Segments driven by one matched piece.

    Parameters
    ----------
    seg, off : numpy.ndarray
        Chosen segment index and offset (m) of each kept fix of the piece, in order.
    t_first, t_last : numpy.ndarray
        Time (epoch s) of the first and last original fix each kept fix stands for.
    n_fix : numpy.ndarray of int64
        Original fixes each kept fix stands for.
    stay : numpy.ndarray of bool
        The decoded transition into each fix stays on the previous fix's segment (no route;
        a small step back is GPS noise).
    limit : float
        Search bound for route reconstruction (Viterbi already proved a route exists).
    length, ... heap_v
        The network and the router's search state (:meth:`Router.kernel_args`).

    Returns
    -------
    path, t_enter, t_exit, fraction, n_fixes : numpy.ndarray
        One entry per driven segment, in driving order.
    """
    path, starts_a, cum, pidx = _route(seg, off, stay, limit, length, succ_ptr, succ_idx, rev,
                                       uturn_pen, dist, pred, seen, done, tmark, stamp, heap_d,
                                       heap_v)
    m = len(seg)
    n = len(path)
    xs = np.empty(2 * m)
    ts = np.empty(2 * m)
    for k in range(m):
        xs[2 * k] = cum[k]
        xs[2 * k + 1] = cum[k]
        ts[2 * k] = t_first[k]
        ts[2 * k + 1] = t_last[k]
    enter = np.interp(starts_a, xs, ts)
    enter[0] = t_first[0]
    exit_ = np.empty(n)
    exit_[:-1] = enter[1:]
    exit_[-1] = t_last[-1]
    counts = np.zeros(n, np.int64)
    for k in range(m):
        counts[pidx[k]] += n_fix[k]
    frac = np.ones(n)
    l0 = length[path[0]]
    l1 = length[path[-1]]
    last_end = cum[-1] - starts_a[-1]
    if n == 1:
        frac[0] = (last_end - off[0]) / l0 if l0 > 0 else 1.0
    else:
        frac[0] = (l0 - off[0]) / l0 if l0 > 0 else 1.0
        frac[-1] = last_end / l1 if l1 > 0 else 1.0
    frac = np.minimum(np.maximum(frac, 0.0), 1.0)
    # A fix exactly at a junction gives a zero-length boundary segment: fold it into its
    # neighbour so that no segment is reported as driven for 0 m.
    lo, hi = 0, n
    if hi - lo > 1 and frac[lo] <= 0.0:
        enter[lo + 1] = enter[lo]
        counts[lo + 1] += counts[lo]
        lo += 1
    if hi - lo > 1 and frac[hi - 1] <= 0.0:
        exit_[hi - 2] = exit_[hi - 1]
        counts[hi - 2] += counts[hi - 1]
        hi -= 1
    return (path[lo:hi].copy(), enter[lo:hi].copy(), exit_[lo:hi].copy(), frac[lo:hi].copy(),
            counts[lo:hi].copy())
