"""The compact alternative to the route store: a Markov chain of the driver's turns.

The paper's Appendix: "a junction between road segments in a journey defines a state ...
measured turning probabilities at each junction are used to construct the entries of P".
Here the chain's state is the segment the car is on (order 1) or the last k segments
(order k); its transitions are counted from the driven trips, with one extra absorbing
outcome ``''`` = the trip ended on this segment. Counts of every context length 0..k-1 are
kept, so an unseen context backs off to the longest shorter one that was seen.

p_s^i, the probability of driving segment s before the trip ends when the car is on r_i, is
a hitting probability of this absorbing chain. It is computed exactly with sparse linear
algebra over the states reachable from r_i:

* the expected number of visits to every state, v = e_0 (I - Q)^-1 (one LU solve);
* a segment that lies on no cycle of the reachable chain is visited at most once on any
  path, so its visiting probability equals its expected number of visits;
* a segment on a cycle with a single state j (always so for order 1) is reached with
  probability N[0, j] / N[j, j], N = (I - Q)^-1, the diagonal entries solved with the
  same LU factors;
* a segment on a cycle with several states (order >= 2) has the set of its states made
  absorbing and the hitting probability solved for directly.
"""

from __future__ import annotations

from collections import Counter, defaultdict
from collections.abc import Iterable, Sequence

import duckdb
import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.sparse.linalg import splu, spsolve

from pipeline.mine.probability import END

Context = tuple[str, ...]


def count_transitions(sequences: Iterable[Sequence[str]], order: int = 1) -> Counter:
    """Transition counts of every context length 0..order-1.

    Parameters
    ----------
    sequences : iterable of sequence of str
        Canonical driven sequences.
    order : int
        Markov order k >= 1: the next segment depends on the current one and the k-1 before.

    Returns
    -------
    collections.Counter
        (context, from_segment, to_segment) -> count, ``to_segment == ''`` at a trip's end.
    """
    if order < 1:
        raise ValueError(f"Markov order must be at least 1 (got {order})")
    counts: Counter = Counter()
    for seq in sequences:
        seq = list(seq)
        for j, cur in enumerate(seq):
            nxt = seq[j + 1] if j + 1 < len(seq) else END
            for L in range(0, min(order - 1, j) + 1):
                counts[(tuple(seq[j - L : j]), cur, nxt)] += 1
    return counts


class MarkovModel:
    """Transition counts with back-off, and visiting probabilities computed from them.

    Parameters
    ----------
    counts : mapping
        (context, from, to) -> count, as from :func:`count_transitions`.
    order : int
        The model's order k; when None, one more than the longest context in ``counts``.
    """

    def __init__(self, counts, order: int | None = None):
        self.counts = Counter(counts)
        longest = max((len(c) for c, _, _ in self.counts), default=0)
        self.order = int(order) if order is not None else longest + 1
        self._next: dict[tuple[Context, str], dict[str, float]] = {}
        raw: dict[tuple[Context, str], Counter] = defaultdict(Counter)
        for (ctx, a, b), c in self.counts.items():
            if c > 0:
                raw[(tuple(ctx), a)][b] += c
        for key, ctr in raw.items():
            tot = sum(ctr.values())
            self._next[key] = {b: c / tot for b, c in ctr.items()}

    def next_distribution(self, history: Sequence[str]) -> dict[str, float] | None:
        """Distribution of the next segment (``''`` = trip ends) after ``history``.

        Uses the longest seen context among the last ``order - 1`` segments before the
        current one (back-off); None when the current segment was never driven.
        """
        cur = history[-1]
        longest = min(self.order - 1, len(history) - 1)
        for L in range(longest, -1, -1):
            d = self._next.get((tuple(history[len(history) - 1 - L : len(history) - 1]), cur))
            if d is not None:
                return d
        return None

    def rows(self) -> list[tuple[list[str], str, str, int]]:
        """(context, from, to, count) rows, sorted (deterministic table contents)."""
        return sorted((list(c), a, b, int(n)) for (c, a, b), n in self.counts.items())

    def visit_probabilities(self, origin: str, prefix: Sequence[str] | None = None) -> dict[str, float]:
        """p_s: probability of driving s before the trip ends, being on ``origin`` after ``prefix``.

        Parameters
        ----------
        origin : str
        prefix : sequence of str, optional
            Segments driven so far this trip, ending with ``origin`` (only the last
            ``order - 1`` before the origin matter).

        Returns
        -------
        dict
            segment -> p in [0, 1], ``p[origin] == 1``; empty when ``origin`` was never driven.
        """
        hist = list(prefix) if prefix else [origin]
        if hist[-1] != origin:
            raise ValueError("prefix must end with the origin segment")
        s0 = tuple(hist[-self.order :])
        if self.next_distribution(s0) is None:
            return {}
        states, Q = self._reachable(s0)
        n = len(states)
        A = (sp.identity(n, format="csc") - Q).tocsc()
        e0 = np.zeros(n)
        e0[0] = 1.0
        try:
            lu = splu(A)
        except RuntimeError:
            # Singular: a backed-off order-k chain can contain a loop with no observed way
            # out. A vanishing leak to "trip ends" keeps the chain absorbing.
            Q = Q * (1 - 1e-9)
            A = (sp.identity(n, format="csc") - Q).tocsc()
            lu = splu(A)
        visits = lu.solve(e0, trans="T")  # row 0 of N = (I - Q)^-1
        seg_of = [st[-1] for st in states]
        cyclic = self._cyclic_segments(seg_of, Q)
        p: dict[str, float] = defaultdict(float)
        for i, s in enumerate(seg_of):
            if s not in cyclic:
                p[s] += visits[i]
        members: dict[str, list[int]] = defaultdict(list)
        for i, s in enumerate(seg_of):
            if s in cyclic:
                members[s].append(i)
        # A segment with a single state j: P(hit j) = N[0, j] / N[j, j] (first passage, then
        # the expected returns); the diagonal entries come from the same LU factors.
        single = [idx[0] for idx in members.values() if len(idx) == 1]
        for chunk in range(0, len(single), 256):
            cols = single[chunk : chunk + 256]
            E = np.zeros((n, len(cols)))
            E[cols, np.arange(len(cols))] = 1.0
            diag = lu.solve(E)[cols, np.arange(len(cols))]
            for j, d in zip(cols, diag):
                p[seg_of[j]] = visits[j] / d
        # Several states of one segment (order >= 2): make them absorbing and solve.
        for s, idx in members.items():
            if len(idx) > 1:
                p[s] = self._hitting(Q, idx)
        p[origin] = 1.0
        return {s: float(min(1.0, max(0.0, v))) for s, v in p.items()}

    def _reachable(self, s0: Context) -> tuple[list[Context], sp.csr_matrix]:
        """States reachable from ``s0`` and the transient transition matrix Q among them."""
        index = {s0: 0}
        states = [s0]
        rows, cols, vals = [], [], []
        i = 0
        while i < len(states):
            st = states[i]
            for to, pr in (self.next_distribution(st) or {}).items():
                if to == END:
                    continue
                nxt = (st + (to,))[-self.order :]
                j = index.get(nxt)
                if j is None:
                    j = index[nxt] = len(states)
                    states.append(nxt)
                rows.append(i)
                cols.append(j)
                vals.append(pr)
            i += 1
        n = len(states)
        return states, sp.csr_matrix((vals, (rows, cols)), shape=(n, n))

    @staticmethod
    def _cyclic_segments(seg_of: list[str], Q: sp.csr_matrix) -> set[str]:
        """Segments that lie on a cycle of the reachable chain (may be driven twice)."""
        names = sorted(set(seg_of))
        idx = {s: k for k, s in enumerate(names)}
        coo = Q.tocoo()
        r = np.array([idx[seg_of[i]] for i in coo.row], dtype=np.int64)
        c = np.array([idx[seg_of[j]] for j in coo.col], dtype=np.int64)
        m = len(names)
        G = sp.csr_matrix((np.ones(len(r)), (r, c)), shape=(m, m))
        _, labels = connected_components(G, directed=True, connection="strong")
        size = np.bincount(labels, minlength=m)
        out = {names[k] for k in range(m) if size[labels[k]] > 1}
        out |= {names[a] for a, b in zip(r, c) if a == b}
        return out

    @staticmethod
    def _hitting(Q: sp.csr_matrix, target: list[int]) -> float:
        """Probability of reaching any state in ``target`` from state 0 before absorption."""
        if 0 in target:
            return 1.0
        n = Q.shape[0]
        keep = np.setdiff1d(np.arange(n), np.array(target))
        Qbb = Q[keep][:, keep]
        b = np.asarray(Q[keep][:, target].sum(axis=1)).ravel()
        h = spsolve((sp.identity(len(keep), format="csc") - Qbb).tocsc(), b)
        h = np.atleast_1d(h)
        return float(h[int(np.searchsorted(keep, 0))])


def write_transitions(con: duckdb.DuckDBPyConnection, vehicle: str, model: MarkovModel) -> int:
    """Replace ``vehicle``'s rows of ``transitions``; returns rows written."""
    con.execute("DELETE FROM transitions WHERE vehicle_id = ?", [vehicle])
    rows = [(vehicle, ctx, a, b, n) for ctx, a, b, n in model.rows()]
    if rows:
        con.executemany(
            "INSERT INTO transitions (vehicle_id, context, from_segment_id, to_segment_id, count) "
            "VALUES (?, ?, ?, ?, ?)",
            rows,
        )
    return len(rows)


def load_markov(con: duckdb.DuckDBPyConnection, vehicle: str) -> MarkovModel:
    """The Markov model of ``vehicle`` from ``transitions`` (empty model when none)."""
    rows = con.execute(
        "SELECT coalesce(context, []::VARCHAR[]), from_segment_id, to_segment_id, count "
        "FROM transitions WHERE vehicle_id = ?",
        [vehicle],
    ).fetchall()
    return MarkovModel({(tuple(c), a, b): int(n) for c, a, b, n in rows})


def storage_bytes(routes: Iterable[tuple[str, Sequence[str], int]] | None = None,
                  transitions: Iterable[tuple[Sequence[str], str, str, int]] | None = None) -> int:
    """Bytes needed to store a route store or a transition table (ids as text + 8-byte counts).

    The same plain measure for both, so the two models compare fairly: every segment id
    stored costs its UTF-8 length, every count 8 bytes.
    """
    total = 0
    for _, segs, _ in routes or []:
        total += sum(len(s.encode()) for s in segs) + 8
    for ctx, a, b, _ in transitions or []:
        total += sum(len(s.encode()) for s in ctx) + len(a.encode()) + len(b.encode()) + 8
    return total
