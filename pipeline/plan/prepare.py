"""One vehicle's problem made ready for a solver (:class:`Prepared`) and solved.

Shared by the stand-alone instances (:mod:`pipeline.plan.solve`), the fleets
(:mod:`pipeline.plan.fleet`) and the planning stage. Problems 1 and 3 go through the exact knapsack path (ties get equal x); Problem 2 through
HiGHS. Route probabilities come from :mod:`pipeline.mine.probability` (the paper's formula);
only the part of each route from the origin on counts.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.constructs.route import Route
from pipeline.constructs.schedule import SegmentData
from pipeline.mine.probability import consistent_routes, segment_probabilities
from pipeline.plan.knapsack import FEAS_TOL, solve_knapsack
from pipeline.plan.problems import KnapsackLP, RobustLP


@dataclass
class Prepared:
    """One vehicle's problem in array form: columns are the segments reachable from the origin."""

    problem: str
    origin: str
    budget: float
    seg_ids: list[str]
    p: np.ndarray
    e: np.ndarray
    d: np.ndarray
    f: np.ndarray
    forced: np.ndarray
    route_ids: list[str]
    route_cols: list[np.ndarray]

    @property
    def cost(self) -> np.ndarray:
        """Expected energy of driving each segment fully electric: p_s ē_s."""
        return self.p * self.e

    @property
    def ratio(self) -> np.ndarray:
        """Objective gain per kWh of expected energy: d_s (Problem 3: d_s f_s)."""
        return self.d * self.f if self.problem == "flow" else self.d

    @property
    def value(self) -> np.ndarray:
        """Objective coefficient of x_s: p_s d_s ē_s (Problem 3: times f_s)."""
        return self.cost * self.ratio

    def route_energy(self, x: np.ndarray) -> np.ndarray:
        """EV energy each route would use under plan x."""
        return np.array([float(self.e[c] @ x[c]) for c in self.route_cols])

    def green_need(self) -> tuple[float, str]:
        """Budget the green zones need, and where (expected energy, or the worst route)."""
        if self.problem == "robust":
            need = [float(self.e[c][self.forced[c]].sum()) for c in self.route_cols]
            k = int(np.argmax(need)) if need else 0
            return (need[k] if need else 0.0), f"on route {self.route_ids[k]}" if need else ""
        return float(self.cost[self.forced].sum()), "of expected energy"


def prepare(problem: str, origin: str, budget: float, routes: tuple[Route, ...],
            segments: dict[str, SegmentData], green: frozenset[str]) -> Prepared:
    """Probabilities and arrays for one origin (segments ordered as first met on the routes)."""
    probs = segment_probabilities(routes, origin)
    seg_ids: list[str] = []
    index: dict[str, int] = {}
    route_ids, rest = [], []
    for rid, _, tail in consistent_routes(routes, origin):
        route_ids.append(rid)
        for s in tail:
            if s not in index:
                index[s] = len(seg_ids)
                seg_ids.append(s)
        rest.append(np.array(sorted({index[s] for s in tail}), dtype=np.int64))
    sd = [segments[s] for s in seg_ids]
    return Prepared(
        problem=problem, origin=origin, budget=float(budget), seg_ids=seg_ids,
        p=np.array([float(probs[s]) for s in seg_ids]),
        e=np.array([s.energy_kwh for s in sd]), d=np.array([s.pedestrians for s in sd]),
        f=np.array([s.flow for s in sd]), forced=np.array([s in green for s in seg_ids], dtype=bool),
        route_ids=route_ids, route_cols=rest,
    )


def solve_prepared(pr: Prepared, solver: str = "exact") -> tuple[str, np.ndarray, float]:
    """Solve a prepared problem; ``solver`` = ``exact`` (knapsack, P1/P3) or ``highs``."""
    if pr.problem == "robust":
        lp = RobustLP(pr.e, pr.route_cols, pr.value, pr.forced)
        return lp.solve(pr.budget)
    if solver == "exact":
        r = solve_knapsack(pr.cost, pr.ratio, pr.budget, pr.forced)
        return r.status, r.x, r.objective
    return KnapsackLP(pr.cost, pr.ratio, pr.forced).solve(pr.budget)


def green_message(pr: Prepared, who: str = "") -> str:
    """Why green zones make a problem infeasible, with the least budget that would do."""
    need, where = pr.green_need()
    zones = ", ".join(s for s, g in zip(pr.seg_ids, pr.forced) if g)
    return (f"{who}green_zones ({zones}) need {need:.6g} kWh {where} but {who}budget_kwh is "
            f"{pr.budget:.6g}; best achievable: the least budget that covers them is {need:.6g} kWh")


__all__ = ["Prepared", "prepare", "solve_prepared", "green_message", "FEAS_TOL"]
