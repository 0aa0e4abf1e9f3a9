"""Precomputed schedules: the current segment's EV fraction as a function of remaining energy.

The car re-plans on every segment and applies only the current segment's x, so the table
needs ``x_i^i(E)`` for each origin i and hour (density, hence the ranking, changes by hour).

Problems 1/3 (continuous knapsack, see knapsack.py): on origin i, p_i = 1 and the greedy
fills tie groups in decreasing ratio. With ``a`` = expected energy Σ p_s ē_s of the segments
ranked strictly above i and ``c`` = that of i's tie group (i's own ē_i when it has no tie),
i's group receives nothing until E > a, then (E − a)/c each, up to 1:

    x_i^i(E) = clamp((E − a) / c, 0, 1)            (c = 0: the origin costs nothing, x = 1)

Problem 2 has the same form with ``c = ē_i`` and ``a`` the budget at which the marginal value
of energy for the rest of the routes falls to d_i — one small LP per origin × hour, see
:class:`pipeline.plan.problems.RobustThreshold` for the derivation. The tests check it against
the exact piecewise-linear ``x_i(E)`` traced by :meth:`~pipeline.plan.problems.RobustLP.breakpoints`
and against direct solves.
"""

from __future__ import annotations

import numpy as np

from pipeline.constructs.schedule import ScheduleTable
from pipeline.mine.probability import consistent_routes, segment_probabilities
from pipeline.plan.inputs import HOURS, PlanInputs
from pipeline.plan.knapsack import TIE_RTOL
from pipeline.plan.problems import RobustThreshold
from pipeline.progress import track


#: The problems whose schedule is closed form per origin (Problems 1 and 3: no LP). Solving one
#: vehicle's origins costs less than loading its inputs (0.06 s against 0.09 s on the fleet
#: bench) and about as much as pickling its origin batches for a worker (7 MB for 20 vehicles).
CLOSED_FORM_PROBLEMS = frozenset({"expected", "flow"})


def x_closed_form(a: float, c: float, budget: float) -> float:
    """``clamp((E − a)/c, 0, 1)``; 1 when the origin's group costs nothing."""
    if c <= 0:
        return 1.0
    return min(max((budget - a) / c, 0.0), 1.0)


def closed_form(cost: np.ndarray, ratio: np.ndarray, col: int) -> tuple[np.ndarray, np.ndarray]:
    """``a`` and ``c`` for origin column ``col`` at every hour.

    Parameters
    ----------
    cost : ndarray (n,)
        p_s ē_s (``cost[col] = ē_i`` since p_i = 1).
    ratio : ndarray (H, n)
        d_s (× f_s) per hour.
    col : int

    Returns
    -------
    a, c : ndarray (H,)
    """
    r_i = ratio[:, col:col + 1]
    tie = np.abs(ratio - r_i) <= TIE_RTOL * np.maximum(np.abs(ratio), np.abs(r_i))
    above = (ratio > r_i) & ~tie
    pos = cost > 0
    a = (above & pos) @ cost
    c = (tie & pos) @ cost
    if cost[col] <= 0:
        c = np.zeros_like(c)
    return a, c


def origin_arrays(inp: PlanInputs, origin: str, with_routes: bool = True
                  ) -> tuple[np.ndarray, np.ndarray, list[np.ndarray], int]:
    """Global column indices, probabilities, routes (local columns; only ``with_routes``,
    which Problem 2 needs) and the origin's column."""
    routes = inp.routes_through(origin)
    probs = segment_probabilities(routes, origin)
    keys = list(probs)
    local = {s: k for k, s in enumerate(keys)}
    idx = np.fromiter((inp.index[s] for s in keys), dtype=np.int64, count=len(keys))
    p = np.fromiter((float(probs[s]) for s in keys), dtype=float, count=len(keys))
    rcols = []
    for _, _, tail in (consistent_routes(routes, origin) if with_routes else ()):
        rcols.append(np.array(sorted({local[s] for s in tail}), dtype=np.int64))
    return idx, p, rcols, local[origin]


def compute_schedule(inp: PlanInputs, problem: str = "expected", progress: bool = True) -> ScheduleTable:
    """Schedules for every origin segment × hour of one vehicle.

    Parameters
    ----------
    inp : PlanInputs
    problem : {"expected", "robust", "flow"}

    Returns
    -------
    ScheduleTable
    """
    origins = list(inp.by_segment)
    O = len(origins)
    a = np.zeros((O, HOURS))
    c = np.zeros((O, HOURS))
    own = np.zeros(O)
    miss = np.zeros((O, HOURS), dtype=bool)
    it = track(range(O), f"plan {inp.vehicle} ({problem})", total=O) if progress else range(O)
    for o in it:
        origin = origins[o]
        idx, p, rcols, col = origin_arrays(inp, origin, with_routes=problem == "robust")
        e = inp.energy[idx]
        own[o] = e[col]
        miss[o] = ~inp.density_known[:, idx[col]]
        ratio = inp.density[:, idx]
        if problem == "flow":
            ratio = ratio * inp.flow[:, idx]
        if problem in CLOSED_FORM_PROBLEMS:
            a[o], c[o] = closed_form(p * e, ratio, col)
            continue
        if len({r.tobytes() for r in rcols}) == 1:
            # One distinct route ahead: every p_s = 1 and its constraint is the expected-energy
            # one, so Problem 2 is Problem 1 here (and ties share equally, as there).
            a[o], c[o] = closed_form(e, ratio, col)
            continue
        th = RobustThreshold(e, rcols, col)  # built once per origin; hours change its costs
        done: dict[bytes, float] = {}
        for h in range(HOURS):
            val = p * ratio[h] * e
            key = val.tobytes()
            if key not in done:
                done[key] = th.threshold(val, ratio[h, col])
            a[o, h] = done[key]
        c[o] = e[col]
    return ScheduleTable(
        vehicle=inp.vehicle, problem=problem, energy=inp.energy_source, origins=origins, hours=HOURS,
        a=a, c=c, own_energy=own, density_missing=miss, lineage=inp.lineage(),
    )
