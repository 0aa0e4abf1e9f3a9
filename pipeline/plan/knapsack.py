"""Exact fast path for Problems 1 and 3: a continuous knapsack solved greedily.

Problem 1 (and 3) is ``max Σ w_s r_s x_s  s.t.  Σ w_s x_s <= E, 0 <= x_s <= 1`` with cost
``w_s = p_s ē_s`` and ranking ratio ``r_s = d_s`` (Problem 3: ``d_s f_s``). Each unit of budget
spent on s earns ``r_s``, so an optimum fills segments in decreasing ``r_s`` (Dantzig's greedy
is exact for the LP relaxation of a knapsack, which this is). Segments with equal ratio form a
tie group and receive the same fraction: the LP is indifferent between them and the contract
(the paper's Y-network figures) asks for equal x. Green zones are forced to x = 1 first and
their cost reserved; segments that cost nothing are driven electric (x = 1) for free.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Two ratios closer than this (relative) are one tie group.
TIE_RTOL = 1e-12
#: Budget shortfall below this counts as feasible (matches the HiGHS tolerance we set).
FEAS_TOL = 1e-10


@dataclass
class KnapsackResult:
    """Greedy solution: status, x (aligned with the inputs), objective and energy used."""

    status: str
    x: np.ndarray
    objective: float
    used: float
    forced_cost: float


def tie_groups(ratio: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Order segments by decreasing ratio and label their tie groups.

    Returns
    -------
    order : ndarray of int
        Indices sorted by decreasing ratio (stable).
    group : ndarray of int
        ``group[k]`` is the tie-group number of ``order[k]`` (0 = highest ratio).
    """
    order = np.argsort(-ratio, kind="stable")
    r = ratio[order]
    if len(r) == 0:
        return order, np.zeros(0, dtype=np.int64)
    scale = np.maximum(np.abs(r[:-1]), np.abs(r[1:]))
    new = np.abs(r[:-1] - r[1:]) > TIE_RTOL * scale
    group = np.concatenate([[0], np.cumsum(new)])
    return order, group


def solve_knapsack(cost: np.ndarray, ratio: np.ndarray, budget: float,
                   forced: np.ndarray | None = None) -> KnapsackResult:
    """Solve ``max Σ cost·ratio·x  s.t.  Σ cost·x <= budget, 0 <= x <= 1, x[forced] = 1``.

    Parameters
    ----------
    cost : ndarray
        ``p_s ē_s`` per segment (>= 0).
    ratio : ndarray
        ``d_s`` or ``d_s f_s`` per segment (>= 0).
    budget : float
        Available energy E (kWh).
    forced : ndarray of bool, optional
        Green zones (x fixed at 1).

    Returns
    -------
    KnapsackResult
        ``status`` is ``infeasible`` when the forced segments alone cost more than the budget.
    """
    cost = np.asarray(cost, dtype=float)
    ratio = np.asarray(ratio, dtype=float)
    n = len(cost)
    forced = np.zeros(n, dtype=bool) if forced is None else np.asarray(forced, dtype=bool)
    x = np.zeros(n)
    x[forced] = 1.0
    x[cost <= 0] = 1.0
    forced_cost = float(cost[forced].sum())
    if forced_cost > budget + FEAS_TOL:
        return KnapsackResult("infeasible", x, float("nan"), forced_cost, forced_cost)
    left = budget - forced_cost
    free = np.flatnonzero(~forced & (cost > 0))
    order, group = tie_groups(ratio[free])
    idx = free[order]
    if len(idx):
        gcost = np.bincount(group, weights=cost[idx])
        before = np.concatenate([[0.0], np.cumsum(gcost)[:-1]])
        # Denormal group costs overflow to inf; the clip turns that into the right 0 or 1.
        with np.errstate(over="ignore"):
            frac = np.clip((left - before) / gcost, 0.0, 1.0)
        x[idx] = frac[group]
    used = float(cost @ x)
    return KnapsackResult("optimal", x, float((cost * ratio) @ x), used, forced_cost)
