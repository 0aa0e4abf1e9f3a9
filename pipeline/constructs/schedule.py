"""A schedule and what it is solved from: one optimisation instance, its solution, the schedule table.

An :class:`Instance` is what ``kerb solve`` reads from JSON and what ``kerb plan`` builds from
the tables for one origin segment and hour. A :class:`Solution` is what every solver (the exact
knapsack path or HiGHS) returns, so the two can be compared field by field.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from pipeline.constructs.route import Route

#: Contract names of the three problems of the paper.
PROBLEMS = ("expected", "robust", "flow")


@dataclass(frozen=True)
class SegmentData:
    """What the planner knows of a segment: EV energy ē_s, pedestrians d_s, relative flow f_s."""

    energy_kwh: float
    pedestrians: float = 0.0
    flow: float = 1.0


@dataclass(frozen=True)
class FleetGroup:
    """Identical vehicles sharing an origin, a budget and a route store."""

    group_id: str
    vehicles: float
    budget_kwh: float
    origin: str
    routes: tuple[Route, ...]


@dataclass(frozen=True)
class Instance:
    """One planning problem (paper Problems 1–3), single vehicle or fleet.

    With ``fleet`` non-empty the top-level ``routes``/``budget_kwh``/``origin`` are unused.
    """

    problem: str
    segments: dict[str, SegmentData]
    budget_kwh: float = 0.0
    origin: str = ""
    routes: tuple[Route, ...] = ()
    green_zones: frozenset[str] = frozenset()
    fleet: tuple[FleetGroup, ...] = ()
    pollutant_caps: dict[str, float] = field(default_factory=dict)


@dataclass
class Solution:
    """The answer to an :class:`Instance` (the ``kerb solve --json`` fields).

    ``x`` is ``{segment: fraction}`` for one vehicle, ``{group: {segment: fraction}}`` for a fleet.
    """

    status: str
    objective: float | None
    x: dict
    probabilities: dict
    expected_energy_kwh: float | dict | None = None
    worst_route_energy_kwh: float | dict | None = None
    pollutant_units: dict | None = None
    message: str = ""
    #: When infeasible: the binding constraint and the best value reachable on it.
    best_achievable: dict | None = None

    def as_dict(self) -> dict:
        """The JSON shape of ``kerb solve``."""
        out = {
            "status": self.status,
            "objective": self.objective,
            "x": self.x,
            "probabilities": self.probabilities,
            "expected_energy_kwh": self.expected_energy_kwh,
            "worst_route_energy_kwh": self.worst_route_energy_kwh,
            "message": self.message,
        }
        if self.pollutant_units is not None:
            out["pollutant_units"] = self.pollutant_units
        if self.best_achievable is not None:
            out["best_achievable"] = self.best_achievable
        return out


@dataclass
class ScheduleTable:
    """Precomputed x_i^i(E) for every origin segment i × hour of one vehicle.

    Every problem: ``x = 1 if c <= 0 else clamp((E - a) / c, 0, 1)``. Problems 1/3: ``a[o, h]``
    is the expected energy of the segments ranked above the origin, ``c[o, h]`` that of the
    origin's tie group. Problem 2: ``a`` is the budget the rest of the routes gets first,
    ``c = ē_origin`` (see :class:`pipeline.plan.problems.RobustThreshold`).
    """

    vehicle: str
    problem: str
    energy: str
    origins: list[str]
    hours: int
    a: object = None                 # ndarray (O, H)
    c: object = None                 # ndarray (O, H)
    own_energy: object = None        # ndarray (O,)
    density_missing: object = None   # ndarray (O, H) bool: origin had no density that hour
    lineage: dict = field(default_factory=dict)
