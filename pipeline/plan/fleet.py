"""Fleets: groups of identical vehicles, pollutant units, and caps solved jointly.

Pollutant units on s are ``Σ_groups vehicles × p_s × pedestrians_s × (1 − x_s)``. Without caps
each group solves its own problem (the paper's distributed Problem 3). With ``pollutant_caps``
the groups are coupled and solved as one LP in HiGHS. When that LP is infeasible the answer
names the binding constraint and the best achievable value: for a cap, the lowest pollutant
units reachable on that segment when every group spends its budget there first.
"""

from __future__ import annotations

import numpy as np

from pipeline.constructs.schedule import Instance, Solution
from pipeline.plan.problems import SparseLP
from pipeline.plan.prepare import Prepared, green_message, prepare, solve_prepared

_CAP_TOL = 1e-7


def _units(groups: list[tuple[float, Prepared]], xs: list[np.ndarray]) -> dict[str, float]:
    out: dict[str, float] = {}
    for (v, pr), x in zip(groups, xs):
        for s, p, d, xi in zip(pr.seg_ids, pr.p, pr.d, x):
            out[s] = out.get(s, 0.0) + float(v * p * d * (1.0 - xi))
    return out


def _joint_lp(groups: list[tuple[float, Prepared]], caps: dict[str, float], with_caps: bool = True):
    """The coupled LP: a block of columns per group, its own energy rows, the cap rows."""
    offs = np.cumsum([0] + [len(pr.seg_ids) for _, pr in groups])
    cost, lo, rows, rlo, rhi = [], [], [], [], []
    for (v, pr), o in zip(groups, offs):
        cost.append(v * pr.value)
        lo.append(pr.forced.astype(float))
        if pr.problem == "robust":
            for c in pr.route_cols:
                rows.append((o + c, pr.e[c]))
                rlo.append(-np.inf)
                rhi.append(pr.budget)
        else:
            nz = np.flatnonzero(pr.cost)
            rows.append((o + nz, pr.cost[nz]))
            rlo.append(-np.inf)
            rhi.append(pr.budget)
    cap_coef = {}
    for s in caps:
        idx, val = [], []
        for (v, pr), o in zip(groups, offs):
            if s in pr.seg_ids:
                j = pr.seg_ids.index(s)
                idx.append(o + j)
                val.append(v * pr.p[j] * pr.d[j])
        cap_coef[s] = (np.array(idx, dtype=np.int64), np.array(val))
        if with_caps and idx:
            # units = Σ val (1 - x) <= cap  <=>  Σ val x >= Σ val - cap
            rows.append(cap_coef[s])
            rlo.append(float(np.sum(val)) - caps[s])
            rhi.append(np.inf)
    n = int(offs[-1])
    lp = SparseLP(np.concatenate(cost) if cost else np.zeros(0), np.concatenate(lo), np.ones(n), rows,
                  np.array(rlo), np.array(rhi))
    return lp, offs, cap_coef


def _split(x: np.ndarray, offs: np.ndarray) -> list[np.ndarray]:
    return [x[a:b] for a, b in zip(offs[:-1], offs[1:])]


def _result(inst, groups, xs, status, objective, message, extra=None) -> Solution:
    gid = [g.group_id for g in inst.fleet]
    sol = Solution(
        status=status, objective=objective,
        x={k: dict(zip(pr.seg_ids, x.tolist())) for k, (_, pr), x in zip(gid, groups, xs)},
        probabilities={k: dict(zip(pr.seg_ids, pr.p.tolist())) for k, (_, pr) in zip(gid, groups)},
        expected_energy_kwh={k: float(pr.cost @ x) for k, (_, pr), x in zip(gid, groups, xs)},
        worst_route_energy_kwh={k: float(pr.route_energy(x).max()) for k, (_, pr), x in zip(gid, groups, xs)},
        pollutant_units=_units(groups, xs), message=message,
    )
    sol.best_achievable = extra
    return sol


def solve_fleet(inst: Instance, solver: str = "exact") -> Solution:
    """Solve every group (jointly when there are pollutant caps).

    Returns
    -------
    Solution
        ``x`` and ``probabilities`` per group; ``pollutant_units`` per segment; ``objective``
        = Σ_groups vehicles × the group's objective.
    """
    groups = [(g.vehicles, prepare(inst.problem, g.origin, g.budget_kwh, g.routes, inst.segments, inst.green_zones))
              for g in inst.fleet]
    # A group whose green zones do not fit its budget is infeasible whatever the caps say.
    solo = [solve_prepared(pr, solver) for _, pr in groups]
    for g, (v, pr), (st, _, _) in zip(inst.fleet, groups, solo):
        if st != "optimal":
            zeros = [np.zeros(len(p.seg_ids)) for _, p in groups]
            return _result(inst, groups, zeros, "infeasible", None, green_message(pr, f"fleet group {g.group_id}: "))
    if not inst.pollutant_caps:
        xs = [x for _, x, _ in solo]
        obj = float(sum(v * o for (v, _), (_, _, o) in zip(groups, solo)))
        return _result(inst, groups, xs, "optimal", obj,
                       f"{inst.problem}: {len(groups)} groups solved independently (no caps)")
    lp, offs, cap_coef = _joint_lp(groups, inst.pollutant_caps)
    st, x, obj = lp.solve()
    if st == "optimal":
        xs = _split(x, offs)
        units = _units(groups, xs)
        caps = ", ".join(f"{s} {units.get(s, 0.0):.6g}/{c:.6g}" for s, c in inst.pollutant_caps.items())
        return _result(inst, groups, xs, "optimal", obj, f"{inst.problem}: groups solved jointly under caps ({caps})")
    return _diagnose(inst, groups, cap_coef)


def _diagnose(inst: Instance, groups, cap_coef) -> Solution:
    """Find the binding cap and the lowest units reachable on it within the budgets."""
    free, offs, _ = _joint_lp(groups, inst.pollutant_caps, with_caps=False)
    best = {}
    plans = {}
    for s, cap in inst.pollutant_caps.items():
        idx, val = cap_coef[s]
        c = np.zeros(free.n)
        c[idx] = val
        free.set_cost(c)
        st, x, most = free.solve()
        best[s] = float(np.sum(val) - most) if st == "optimal" else float("nan")
        plans[s] = x
    over = [s for s, cap in inst.pollutant_caps.items() if best[s] > cap + _CAP_TOL * max(1.0, cap)]
    if over:
        s = max(over, key=lambda k: best[k] - inst.pollutant_caps[k])
        msg = (f"binding constraint: pollutant_caps.{s} = {inst.pollutant_caps[s]:.6g} units; "
               f"best achievable on {s} is {best[s]:.6g} units with every group's budget spent there first")
        if len(over) > 1:
            msg += f" (also unreachable: {', '.join(o for o in over if o != s)})"
        xs = _split(plans[s], offs)
        return _result(inst, groups, xs, "infeasible", None, msg,
                       {"constraint": f"pollutant_caps.{s}", "cap": inst.pollutant_caps[s], "value": best[s]})
    names = ", ".join(inst.pollutant_caps)
    msg = (f"binding constraint: pollutant_caps ({names}) cannot all hold at once although each alone can; "
           "lowest reachable alone: " + ", ".join(f"{s} {best[s]:.6g}" for s in inst.pollutant_caps))
    zeros = [np.zeros(len(pr.seg_ids)) for _, pr in groups]
    return _result(inst, groups, zeros, "infeasible", None, msg,
                   {"constraint": "pollutant_caps", "value": best})
