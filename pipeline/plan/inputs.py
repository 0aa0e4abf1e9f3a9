"""What ``kerb plan`` reads: a vehicle's route store, segment energies, densities and flows.

Gaps are handled explicitly and counted, never silently: a segment with no density for an
hour counts 0 persons, one with no flow for an hour counts a relative flow of 1 (neutral), and
a segment on a route with no energy estimate gets the vehicle's median ē (all three counts are
returned and stored in ``schedules.inputs``).
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field

import numpy as np

from pipeline.errors import KerbError

HOURS = 24


@dataclass
class PlanInputs:
    """Dense arrays over every segment of the vehicle's route store."""

    vehicle: str
    energy_source: str
    routes: list[tuple[str, tuple[str, ...], float]]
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

    def routes_through(self, segment: str) -> list[tuple[str, tuple[str, ...], float]]:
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
    """Read the tables ``routes``, ``segment_energy``, ``pedestrian_density``, ``segment_flow``.

    Parameters
    ----------
    con : duckdb.DuckDBPyConnection
    vehicle : str
    energy : {"mean", "max"}
        Average-Forecast (``mean_kwh``) or Max-Forecast (``max_kwh``).

    Raises
    ------
    KerbError
        No routes or no energy estimates for the vehicle, or a bad ``energy`` option.
    """
    if energy not in ("mean", "max"):
        raise KerbError(f"--energy must be mean or max, got {energy!r}")
    rows = con.execute(
        "SELECT route_id, segments, count FROM routes WHERE vehicle_id = ? AND count > 0 ORDER BY route_id",
        [vehicle]).fetchall()
    if not rows:
        raise KerbError(f"vehicle {vehicle!r}: no routes in table 'routes' (run `kerb mine` first)")
    routes = [(str(r), tuple(s), float(c)) for r, s, c in rows]
    seg_ids = sorted({s for _, segs, _ in routes for s in segs})
    index = {s: k for k, s in enumerate(seg_ids)}
    by_segment: dict[str, list[int]] = defaultdict(list)
    for k, (_, segs, _) in enumerate(routes):
        for s in set(segs):
            by_segment[s].append(k)
    col = "mean_kwh" if energy == "mean" else "max_kwh"
    en = dict(con.execute(
        f"SELECT segment_id, {col} FROM segment_energy WHERE vehicle_id = ? AND {col} IS NOT NULL",
        [vehicle]).fetchall())
    if not en:
        raise KerbError(f"vehicle {vehicle!r}: no {col} in table 'segment_energy' (run `kerb mine` first)")
    fallback = float(np.median(list(en.values())))
    e = np.array([max(float(en.get(s, fallback)), 0.0) for s in seg_ids])
    missing_energy = sum(1 for s in seg_ids if s not in en)
    n = len(seg_ids)
    import pandas as pd

    con.register("_plan_segs", pd.DataFrame({"segment_id": seg_ids}))
    try:
        d, dk = _hourly(con, "pedestrian_density", "persons", index, n)
        f, fk = _hourly(con, "segment_flow", "flow", index, n)
    finally:
        con.unregister("_plan_segs")
    f[~fk] = 1.0
    return PlanInputs(
        vehicle=vehicle, energy_source=energy, routes=routes, seg_ids=seg_ids, index=index, energy=e,
        density=d, flow=f, density_known=dk, by_segment=dict(by_segment), missing_energy=missing_energy,
        missing_density=int((~dk).sum()), missing_flow=int((~fk).sum()),
    )


def _hourly(con, table: str, column: str, index: dict[str, int], n: int) -> tuple[np.ndarray, np.ndarray]:
    vals = np.zeros((HOURS, n))
    known = np.zeros((HOURS, n), dtype=bool)
    got = con.execute(
        f"SELECT t.segment_id, t.hour, t.{column} FROM {table} t JOIN _plan_segs USING (segment_id) "
        f"WHERE t.hour BETWEEN 0 AND {HOURS - 1} AND t.{column} IS NOT NULL").fetchall()
    for s, h, v in got:
        vals[h, index[s]] = max(float(v), 0.0)
        known[h, index[s]] = True
    return vals, known
