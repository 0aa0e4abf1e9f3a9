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

from pipeline.match.routing import Router, dijkstra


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


def piece_rows(router: Router, seg: np.ndarray, off: np.ndarray, t_first: np.ndarray,
               t_last: np.ndarray, n_fix: np.ndarray, stay: np.ndarray, limit: float = 20000.0):
    """Segments driven by one matched piece.

    Parameters
    ----------
    router : Router
        For the routes between consecutive fixes.
    seg, off : numpy.ndarray
        Chosen segment index and offset (m) of each kept fix of the piece, in order.
    t_first, t_last : numpy.ndarray
        Time (epoch s) of the first and last original fix each kept fix stands for.
    n_fix : numpy.ndarray
        Original fixes each kept fix stands for.
    stay : numpy.ndarray of bool
        The decoded transition into each fix stays on the previous fix's segment (no route;
        a small step back is GPS noise).
    limit : float
        Search bound for route reconstruction (Viterbi already proved a route exists).

    Returns
    -------
    list of tuple
        ``(segment_index, t_enter, t_exit, fraction, n_fixes)`` in driving order.
    """
    length = router.net.length
    a = router.kernel_args()
    path, starts_a, cum, pidx = _route(np.asarray(seg, np.int64), np.asarray(off, np.float64),
                                       np.asarray(stay, np.bool_), float(limit), *a[:13])
    path = path.tolist()
    xs = np.repeat(cum, 2)
    ts = np.column_stack([t_first, t_last]).ravel()
    enter = np.interp(starts_a, xs, ts)
    enter[0] = t_first[0]
    exit_ = np.empty_like(enter)
    exit_[:-1] = enter[1:]
    exit_[-1] = t_last[-1]
    counts = np.bincount(pidx, weights=n_fix, minlength=len(path)).astype(np.int64)
    frac = np.ones(len(path))
    seg_len = length[np.asarray(path)]
    first_off = off[0]
    last_end = cum[-1] - starts_a[-1]
    if len(path) == 1:
        frac[0] = (last_end - first_off) / seg_len[0] if seg_len[0] > 0 else 1.0
    else:
        frac[0] = (seg_len[0] - first_off) / seg_len[0] if seg_len[0] > 0 else 1.0
        frac[-1] = last_end / seg_len[-1] if seg_len[-1] > 0 else 1.0
    frac = np.clip(frac, 0.0, 1.0)
    rows = [(path[j], float(enter[j]), float(exit_[j]), float(frac[j]), int(counts[j]))
            for j in range(len(path))]
    # A fix exactly at a junction gives a zero-length boundary segment: fold it into its
    # neighbour so that no segment is reported as driven for 0 m.
    if len(rows) > 1 and rows[0][3] <= 0.0:
        s, te, tx, f, c = rows[1]
        rows = [(s, rows[0][1], tx, f, c + rows[0][4])] + rows[2:]
    if len(rows) > 1 and rows[-1][3] <= 0.0:
        s, te, tx, f, c = rows[-2]
        rows = rows[:-2] + [(s, te, rows[-1][2], f, c + rows[-1][4])]
    return rows
