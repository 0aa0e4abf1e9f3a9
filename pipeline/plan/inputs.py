"""What ``kerb plan`` reads: a vehicle's route store, segment energies, densities and flows.

Built by the one builder :mod:`pipeline.plan.knowledge` (its rule fills the gaps: 0 persons
without density, flow 1 without flow, the vehicle's median ē without energy, ē_max from the
median max/mean ratio); the counts of what was filled are returned and stored in
``schedules.inputs``.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field

import numpy as np

from pipeline.carfile import HOURS
from pipeline.constructs.route import Route
from pipeline.errors import KerbError
from pipeline.plan import knowledge


@dataclass
class PlanInputs:
    """Dense arrays over every segment of the vehicle's route store."""

    vehicle: str
    energy_source: str
    routes: list[Route]
    seg_ids: list[str]
    index: dict[str, int]
    energy: np.ndarray            # (n,) kWh
    density: np.ndarray           # (24, n) persons
    flow: np.ndarray              # (24, n) relative flow
    density_known: np.ndarray     # (24, n) bool
    by_segment: dict[str, list[int]] = field(default_factory=dict)  # segment -> route positions
    missing_energy: int = 0
    missing_density: int = 0
    missing_flow: int = 0

    def routes_through(self, segment: str) -> list[Route]:
        """Only the routes that pass ``segment`` (the others have probability 0 there)."""
        return [self.routes[k] for k in self.by_segment.get(segment, [])]

    def lineage(self) -> dict:
        """What the plan was made from (stored with every schedule row)."""
        return {
            "energy": self.energy_source, "routes": len(self.routes), "segments": len(self.seg_ids),
            "missing_energy_segments": self.missing_energy,
            "missing_density_segment_hours": self.missing_density,
            "missing_flow_segment_hours": self.missing_flow,
        }


def load_inputs(con, vehicle: str, energy: str = "mean") -> PlanInputs:
    """Dense arrays over the route store of ``vehicle``, from the shared builder
    (:func:`pipeline.plan.knowledge.from_tables`, whose one rule fills the gaps).

    Parameters
    ----------
    con : duckdb.DuckDBPyConnection
    vehicle : str
    energy : {"mean", "max"}
        Average-Forecast (ē_mean) or Max-Forecast (ē_max).

    Raises
    ------
    KerbError
        No routes or no energy estimates for the vehicle, or a bad ``energy`` option.
    """
    if energy not in ("mean", "max"):
        raise KerbError(f"--energy must be mean or max, got {energy!r}")
    return dense(knowledge.from_tables(con, vehicle, with_allowance=False), energy)


def dense(k: "knowledge.PlanKnowledge", energy: str = "mean") -> PlanInputs:
    """:class:`PlanInputs` of a :class:`~pipeline.plan.knowledge.PlanKnowledge` (same values)."""
    routes = list(k.routes)
    seg_ids = k.segments()
    index = {s: i for i, s in enumerate(seg_ids)}
    by_segment: dict[str, list[int]] = defaultdict(list)
    for i, (_, segs, _) in enumerate(routes):
        for s in set(segs):
            by_segment[s].append(i)
    d = np.array([k.d(seg_ids, h) for h in range(HOURS)]).reshape(HOURS, len(seg_ids))
    f = np.array([k.f(seg_ids, h) for h in range(HOURS)]).reshape(HOURS, len(seg_ids))
    none = np.zeros(HOURS, bool)
    dk = np.array([k.density_known.get(s, none) for s in seg_ids]).reshape(len(seg_ids), HOURS).T
    gaps = k.gaps(seg_ids, energy)
    return PlanInputs(
        vehicle=k.vehicle, energy_source=energy, routes=routes, seg_ids=seg_ids, index=index,
        energy=k.energy(seg_ids, energy), density=d, flow=f, density_known=dk, by_segment=dict(by_segment),
        missing_energy=gaps["missing_energy_segments"], missing_density=gaps["missing_density_segment_hours"],
        missing_flow=gaps["missing_flow_segment_hours"],
    )
