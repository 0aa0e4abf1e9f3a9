"""Solve one stand-alone instance (``kerb solve``): a single vehicle, or a fleet (see fleet.py).

A single vehicle's problem is prepared and solved by :mod:`pipeline.plan.prepare`; a fleet by
:mod:`pipeline.plan.fleet` (which prepares each group the same way).
"""

from __future__ import annotations

from pipeline.constructs.schedule import Instance, Solution
from pipeline.plan.fleet import solve_fleet
from pipeline.plan.knapsack import FEAS_TOL
from pipeline.plan.prepare import Prepared, green_message, prepare, solve_prepared


def solve_instance(inst: Instance, solver: str = "exact") -> Solution:
    """Solve a parsed instance (single vehicle or fleet).

    Parameters
    ----------
    inst : Instance
    solver : {"exact", "highs"}
        Path for Problems 1/3 (Problem 2 and fleets with caps always use HiGHS).

    Returns
    -------
    Solution
    """
    if inst.fleet:
        return solve_fleet(inst, solver)
    pr = prepare(inst.problem, inst.origin, inst.budget_kwh, inst.routes, inst.segments, inst.green_zones)
    status, x, obj = solve_prepared(pr, solver)
    probs = dict(zip(pr.seg_ids, pr.p.tolist()))
    if status != "optimal":
        return Solution("infeasible", None, {}, probs, message=green_message(pr))
    re = pr.route_energy(x)
    return Solution(
        status="optimal", objective=float(obj), x=dict(zip(pr.seg_ids, x.tolist())), probabilities=probs,
        expected_energy_kwh=float(pr.cost @ x), worst_route_energy_kwh=float(re.max()) if len(re) else 0.0,
        message=f"{pr.problem}: {len(pr.route_ids)} routes through {pr.origin}, {len(pr.seg_ids)} segments",
    )


__all__ = ["Prepared", "prepare", "solve_prepared", "solve_instance", "FEAS_TOL"]
