"""The engine-management strategies compared in validation, each answering "what fraction x of
the segment I am entering do I drive electric?".

All strategies are *online* (the paper's Remark after Problem 1): at every segment entry they
re-plan from the segments driven so far (the route-store prediction conditioned on the prefix,
with the mining stage's back-off to the longest tail some route contains,
:meth:`pipeline.mine.probability.RouteIndex.consistent`), the energy actually left of the trip's
budget (from SUMO's electricity output) and the densities of the trip's hour, and keep only
x of the current segment.

- ``shipped`` — the headline: the file ``kerb export`` writes (the adaptive budget-safe policy,
  :mod:`pipeline.plan.policy`), planned from the training knowledge only, written to a temporary
  file once per validation run (:func:`ship`) and read back through :mod:`pipeline.vehicle` at
  every segment entry exactly as on the car: ``decide(segment, energy left, trip hour, prefix
  since ignition)``.
- ``none_opt`` — the paper's benchmark "None-Opt": no optimisation, the budget spread over the
  predicted remaining route in proportion to the maximum observed ē_s, i.e. one common
  fraction x = E_left / Σ p_s ē_max,s (capped at 1).
- ``average`` — Problem 1 with mean ē_s ("Average-Forecast").
- ``max`` — Problem 1 with max ē_s ("Max-Forecast").
- ``robust`` — Problem 2 (energy constraint on every consistent route) with max ē_s: the
  budget then holds on whichever stored route the driver takes even at the highest observed
  consumption (with mean ē_s a saturated route overruns half of the time). x·ē_max bounds
  the energy of a share x only on average along the segment; as executed (electric head
  first, mode switched one step early) the head and the wait in front of it cost more, by at
  most the segment's realisation allowance a_i measured on the training trips
  (:mod:`pipeline.mine.allowance`). So at each entry Problem 2 is solved with E_left − a_i
  (a reserve for the current segment's realisation error): if x_i > 0 the segment costs at
  most x_i ē_max,i + a_i, which leaves every route's rest of the plan fundable, so the energy
  left never goes below zero while the training bounds hold. Re-planning at the next entry
  starts from the energy actually left.
- ``flow`` — Problem 3 (objective weighted by the relative flow f_s of the hour), mean ē_s.
- ``depleting`` — the factory default: electric from the start until the budget is gone
  (x = E_left / ē_s capped at 1, so the last electric segment is cut where the budget ends).
- ``oracle`` — Problem 1, mean ē_s, with p_s = 1 on the true remaining route (upper bound).

Off the stored routes (no route passes the segment) the predicting reference strategies have no
forecast and keep the budget (x = 0); charge-depleting and the oracle do not need one; ``shipped``
answers as the car does (the Markov fallback of the file, :mod:`pipeline.vehicle`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.mine.probability import RouteIndex
from pipeline.plan.knapsack import solve_knapsack
from pipeline.plan.knowledge import PlanKnowledge as PlanData  # noqa: F401  (the one planner input)
from pipeline.plan.problems import RobustLP
from pipeline.plan.vehicle_file import export_knowledge
from pipeline.vehicle import VehicleSchedule

#: Strategy names in report order, with their labels (the paper's names where it has them).
STRATEGIES = {
    "shipped": "Shipped (export, as on the car)",
    "none_opt": "None-Opt",
    "average": "Average-Forecast (P1)",
    "max": "Max-Forecast (P1)",
    "robust": "Robust (P2)",
    "flow": "Flow (P3)",
    "depleting": "Charge-depleting",
    "oracle": "Oracle (P1, true route)",
}


@dataclass
class Forecast:
    """The planner's view from one segment: columns, p_s and the consistent routes' columns."""

    segs: list[str]
    p: np.ndarray
    route_cols: list[np.ndarray]


def forecast(routes, origin: str, prefix: Sequence[str] | None) -> Forecast | None:
    """p_s over the segments still ahead on the routes consistent with ``prefix`` (None when
    no stored route passes ``origin``); ``routes`` are rows or a :class:`RouteIndex`."""
    idx = routes if isinstance(routes, RouteIndex) else RouteIndex(routes)
    kept, _ = idx.consistent(origin, prefix, backoff=True)
    total = sum(c for _, c, _ in kept)
    if not kept or total <= 0:
        return None
    index: dict[str, int] = {}
    segs: list[str] = []
    acc: list[float] = []
    cols = []
    for _, c, rest in kept:
        col = []
        for s in dict.fromkeys(rest):
            if s not in index:
                index[s] = len(segs)
                segs.append(s)
                acc.append(0.0)
            acc[index[s]] += c
            col.append(index[s])
        cols.append(np.array(col, dtype=np.int64))
    return Forecast(segs, np.array(acc) / total, cols)


def plan(data: PlanData, problem: str, kind: str, fc: Forecast, budget: float, hour: int) -> np.ndarray:
    """Solve Problem 1/2/3 over a forecast; x aligned with ``fc.segs``."""
    if budget <= 0:
        return np.zeros(len(fc.segs))
    e = data.energy(fc.segs, kind)
    d = data.d(fc.segs, hour)
    if problem == "robust":
        status, x, _ = RobustLP(e, fc.route_cols, fc.p * e * d, np.zeros(len(e), bool)).solve(budget)
        return np.clip(x, 0.0, 1.0) if status == "optimal" else np.zeros(len(e))
    ratio = d * data.f(fc.segs, hour) if problem == "flow" else d
    return np.clip(solve_knapsack(fc.p * e, ratio, budget).x, 0.0, 1.0)


@dataclass
class Context:
    """What the car knows when it enters ``segment``."""

    segment: str
    prefix: list[str]            # segments driven this trip, ending with ``segment``
    energy_left_kwh: float       # budget minus EV energy used so far
    hour: int
    true_rest: list[str] | None = None   # oracle only: the true segments from here on
    car: object = None                   # shipped only: the loaded pipeline.vehicle.VehicleSchedule


def ship(con, data: PlanData, work_dir, **policy_options):
    """The export of ``data`` written to ``work_dir`` and loaded back as the car loads it.

    Returns
    -------
    (pipeline.vehicle.VehicleSchedule, dict)
        The loaded file and :func:`pipeline.plan.vehicle_file.export_knowledge`'s facts (size, nodes...).
    """
    path = Path(work_dir) / f"{data.vehicle or 'vehicle'}.shipped.kerb"
    facts = export_knowledge(con, data, path, **policy_options)
    return VehicleSchedule.load(path), facts


def decide_fraction(name: str, data: PlanData, ctx: Context) -> float:
    """x of ``ctx.segment`` under strategy ``name`` (see the module docstring)."""
    left = ctx.energy_left_kwh
    if left <= 0:
        return 0.0
    seg = ctx.segment
    if name == "shipped":
        if ctx.car is None:
            raise ValueError("strategy 'shipped' needs the loaded export (Context.car, see ship())")
        return ctx.car.decide(seg, left, ctx.hour, ctx.prefix)
    if name == "depleting":
        e = float(data.energy([seg])[0])
        return 1.0 if e <= 0 else min(1.0, left / e)
    if name == "oracle":
        rest = list(dict.fromkeys(ctx.true_rest or [seg]))
        fc = Forecast(rest, np.ones(len(rest)), [np.arange(len(rest))])
        return float(plan(data, "expected", "mean", fc, left, ctx.hour)[0])
    fc = forecast(data.index, seg, ctx.prefix)
    if fc is None:
        return 0.0
    if name == "none_opt":
        need = float(fc.p @ data.energy(fc.segs, "max"))
        return 1.0 if need <= 0 else min(1.0, left / need)
    problem, kind = {"average": ("expected", "mean"), "max": ("expected", "max"),
                     "robust": ("robust", "max"), "flow": ("flow", "mean")}[name]
    if name == "robust":
        left -= data.reserve(seg)
        if left <= 0:
            return 0.0
    return float(plan(data, problem, kind, fc, left, ctx.hour)[0])


def sweep_budgets(data: PlanData, origin: str, hour: int, budget: float, n: int = 1000,
                  kind: str = "mean") -> tuple[list[str], np.ndarray]:
    """Mean x per segment over ``n`` budgets linearly spaced in [0, budget] (the paper's
    NewResult1: 1,000 budgets between 0 and 0.22 kWh), Problem 1 from ``origin``."""
    fc = forecast(data.index, origin, None)
    if fc is None:
        return [], np.zeros(0)
    xs = np.zeros(len(fc.segs))
    for b in np.linspace(0.0, budget, n):
        xs += plan(data, "expected", kind, fc, float(b), hour)
    return fc.segs, xs / n
