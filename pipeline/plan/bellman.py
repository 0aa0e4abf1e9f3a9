"""The exact Bellman policy on a scenario tree, by merging slope pieces.

On a tree of segments (a node = a segment driven after a given prefix; the children are what
may come next, with probabilities P(c | n); a trip ending at n is a terminal child with value 0)
the value of arriving at n with energy E is

    V(n, E) = max over x ∈ [0, 1] with x·c_n ≤ E of   w_n·x + G_n(E − x·c_n),
    G_n(E)  = Σ_children P(c | n)·V(c, E).

Every V(n, ·) is concave, non-decreasing and piecewise linear with V(n, 0) = const_n, so it is
kept as its list of slope pieces (slope, length) in decreasing slope (and slope 0 after the
last piece). Then

* G_n is a probability mix of the children's functions: its pieces end at the union of their
  breakpoints, the slope of each is the P-weighted sum of the children's slopes there;
* V(n, ·) is the sup-convolution of G_n with the single piece (w_n/c_n, c_n): the piece is
  merged into G_n's sorted list. Its energy is spent once every piece of G_n with a slope above
  w_n/c_n is funded, so the optimal x is

      x_n(E) = clamp((E − a_n) / c_n, 0, 1),   a_n = Σ lengths of G_n's pieces with slope > w_n/c_n.

  Ties are spent now rather than later (both are optimal in the model; energy kept for a tie is
  what a trip ends with unused, and a segment worth nothing (w = 0) gets what no valuable segment
  ahead needs),

  one threshold per node (and per hour, whose densities change w). A segment that costs
  nothing (c_n = 0) is driven electric (x = 1) and adds w_n to the constant.

Since a_n ≥ 0, x_n·c_n ≤ E at every node: the policy never plans more than the energy left.
A chain (one child, P = 1) just inserts a piece into its child's list, in place; the tests check
the value against the scenario-tree LP with non-anticipativity constraints solved by HiGHS.
"""

from __future__ import annotations

from bisect import bisect_left
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


@dataclass
class Pieces:
    """A concave non-decreasing piecewise-linear function on E >= 0.

    ``keys`` are the negated slopes in increasing order (so :func:`bisect.bisect_left` finds a
    slope's place), ``lens`` the piece lengths (kWh), ``const`` the value at E = 0.
    """

    keys: list
    lens: list
    const: float = 0.0

    def value(self, energy: float) -> float:
        """The function at ``energy`` (kWh)."""
        v, left = self.const, max(float(energy), 0.0)
        for k, ln in zip(self.keys, self.lens):
            if left <= 0:
                break
            if -k <= 0:
                break
            take = min(ln, left)
            v += -k * take
            left -= take
        return v


def mix(parts: Sequence[tuple[float, Pieces]]) -> Pieces:
    """Σ p·f over (p, f) pairs: pieces on the union of the breakpoints (exact)."""
    parts = [(p, f) for p, f in parts if p > 0]
    const = float(sum(p * f.const for p, f in parts))
    parts = [(p, f) for p, f in parts if f.lens]
    if not parts:
        return Pieces([], [], const)
    knots = [np.cumsum(np.asarray(f.lens, dtype=float)) for _, f in parts]
    u = np.unique(np.concatenate(knots))
    slope = np.zeros(len(u))
    for (p, f), k in zip(parts, knots):
        s = np.append(-np.asarray(f.keys, dtype=float), 0.0)
        slope += p * s[np.searchsorted(k, u, side="left")]
    slope = np.minimum.accumulate(slope)  # a sum of non-increasing slopes (rounding aside)
    length = np.diff(u, prepend=0.0)
    # merge neighbours of equal slope (ties of several children), drop empty pieces
    keep = length > 0
    slope, u = slope[keep], u[keep]
    if not len(u):
        return Pieces([], [], const)
    last = np.append(slope[1:] != slope[:-1], True)
    ends = u[last]
    lens = np.diff(ends, prepend=0.0)
    return Pieces((-slope[last]).tolist(), lens.tolist(), const)


def solve_tree(parent: Sequence[int], prob: Sequence[float], cost: Sequence[float],
               weight: Sequence[float]) -> tuple[np.ndarray, Pieces]:
    """Thresholds a_n of every node and the root's value function.

    Parameters
    ----------
    parent : sequence of int
        Parent of each node, -1 for the children of the (virtual) root; a parent comes before
        its children (``parent[n] < n``).
    prob : sequence of float
        P(n | parent(n)); the children of a node may sum to less than 1 (the rest: the trip ends).
    cost : sequence of float
        c_n >= 0, the energy of driving all of n electric (kWh).
    weight : sequence of float
        w_n >= 0, the value of driving all of n electric.

    Returns
    -------
    a : ndarray (N,)
        x_n(E) = clamp((E − a_n)/c_n, 0, 1) (1 where c_n = 0, with a_n = 0).
    root : Pieces
        Σ P(n | root)·V(n, ·) over the root's children: the expected value of the trip at E.
    """
    n_nodes = len(parent)
    kids: list[list[int]] = [[] for _ in range(n_nodes + 1)]
    for n in range(n_nodes):
        p = parent[n]
        if not -1 <= p < n:
            raise ValueError(f"node {n}: parent {p} must come before it")
        kids[p if p >= 0 else n_nodes].append(n)
    funcs: list[Pieces | None] = [None] * n_nodes
    a = np.zeros(n_nodes)

    def gather(children: list[int]) -> Pieces:
        if not children:
            return Pieces([], [], 0.0)
        if len(children) == 1 and prob[children[0]] == 1.0:
            f = funcs[children[0]]
            funcs[children[0]] = None  # only the parent reads it: reuse it in place
            return f
        out = mix([(float(prob[c]), funcs[c]) for c in children])
        for c in children:
            funcs[c] = None
        return out

    for n in range(n_nodes - 1, -1, -1):
        g = gather(kids[n])
        c, w = float(cost[n]), float(weight[n])
        if c <= 0.0:
            g.const += w
        else:
            r = w / c
            pos = bisect_left(g.keys, -r)
            a[n] = float(sum(g.lens[:pos]))
            g.keys.insert(pos, -r)
            g.lens.insert(pos, c)
        funcs[n] = g
    return a, gather(kids[n_nodes])
