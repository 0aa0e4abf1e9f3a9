"""What validation reads: held-out trips, and the planner's knowledge built without them.

Split by time: the newest K matched trips of the vehicle are held out (at most half of its
trips, so that something is left to learn from); the route store and ē_s the online planner
uses are rebuilt from the older trips only with the mining stage's own functions
(:func:`pipeline.mine.routes.build_store`, :func:`pipeline.mine.energy.traversal_energy`,
``observed_stats``, ``model_stats``), so a held-out trip never predicts itself. Densities and
flows are the tables as mined (they describe the city, not the driver).
"""

from __future__ import annotations

from collections import defaultdict

import numpy as np
import pandas as pd

from pipeline.errors import KerbError
from pipeline.mine import energy as energy_mod
from pipeline.mine.routes import build_store, driven_trips
from pipeline.network import sumo_route_for_segments
from pipeline.validate.allowance import realisation_allowance
from pipeline.validate.replay import HeldOutTrip
from pipeline.validate.strategies import PlanData


def pick_vehicle(con, vehicle: str | None) -> str:
    """The vehicle to validate (the only one with matched trips when not given)."""
    known = [r[0] for r in con.execute("SELECT DISTINCT vehicle_id FROM matched_segments ORDER BY 1").fetchall()]
    if vehicle is not None:
        if vehicle not in known:
            raise KerbError(f"--vehicle {vehicle!r}: no matched trips (run `kerb match` first)")
        return vehicle
    if not known:
        raise KerbError("no matched trips to validate (run `kerb match` and `kerb mine` first)")
    if len(known) > 1:
        raise KerbError(f"several vehicles have matched trips ({', '.join(known[:5])}): pass --vehicle")
    return known[0]


def split_trips(con, vehicle: str, k: int) -> tuple[list, list]:
    """(training trips, held-out trips) as :class:`pipeline.constructs.route.DrivenTrip` pieces,
    the newest ``k`` whole trips held out (at most half of the vehicle's trips)."""
    if k < 1:
        raise KerbError(f"--trips {k}: must be at least 1")
    pieces = list(driven_trips(con, vehicle))
    order = list(dict.fromkeys(p.trip_id for p in pieces))  # oldest first
    if len(order) < 2:
        raise KerbError(f"vehicle {vehicle!r}: {len(order)} matched trip(s); validation needs at least 2")
    k = min(k, len(order) // 2)
    held = set(order[-k:])
    return [p for p in pieces if p.trip_id not in held], [p for p in pieces if p.trip_id in held]


def held_out_trips(con, pieces) -> tuple[list[HeldOutTrip], list[dict]]:
    """SUMO routes of the held-out trips (pieces of one trip joined in time order); trips whose
    route SUMO cannot drive are returned as skipped, with the reason."""
    by_trip: dict[str, list] = defaultdict(list)
    for p in pieces:
        by_trip[p.trip_id].append(p)
    out, skipped = [], []
    for tid, ps in by_trip.items():
        segs = [s for p in ps for s in p.segments]
        segs = [s for k, s in enumerate(segs) if k == 0 or segs[k - 1] != s]
        edges = sumo_route_for_segments(con, segs)
        if len(edges) < 1:
            skipped.append({"trip_id": tid, "reason": "no SUMO edges for its segments"})
            continue
        out.append(HeldOutTrip(tid, segs, edges, utc_hour(ps[0].t_start), ps[0].t_start))
    return out, skipped


def utc_hour(t) -> int:
    """Hour of day (UTC, as the density tables are kept) of a timestamp; 12 when unknown."""
    if t is None:
        return 12
    ts = pd.Timestamp(t)
    return int((ts.tz_convert("UTC") if ts.tzinfo else ts).hour)


def plan_data(con, vehicle: str, train) -> PlanData:
    """Route store, ē_s (mean, max) and Robust's realisation allowance from the training
    trips; d_s and f_s per hour."""
    store = build_store(train)
    routes = [(rid, tuple(segs), float(c)) for rid, segs, c in store.as_tuples()]
    if not routes:
        raise KerbError(f"vehicle {vehicle!r}: no training routes left after holding out trips")
    train_ids = {p.trip_id for p in train}
    trav = energy_mod.traversal_energy(con, vehicle)
    trav = trav[trav["trip_id"].isin(train_ids)]
    if trav["electric"].any():
        obs = energy_mod.observed_stats(trav)
        mod, _ = energy_mod.model_stats(con, trav, obs)
        en = pd.concat([f for f in (obs, mod) if len(f)], ignore_index=True)
    else:
        # No decoded signals for the training trips (e.g. GPS-only history): the mined table.
        en = con.execute("SELECT segment_id, mean_kwh, max_kwh FROM segment_energy WHERE vehicle_id = ? "
                         "AND mean_kwh IS NOT NULL", [vehicle]).df()
    if en.empty:
        raise KerbError(f"vehicle {vehicle!r}: no electric traversals in the training trips (ē_s unknown)")
    e_mean = {s: v for s, v in zip(en["segment_id"], en["mean_kwh"].astype(float)) if np.isfinite(v)}
    e_max = _repair_max(e_mean, dict(zip(en["segment_id"], en["max_kwh"].astype(float))))
    fallback = float(np.nanmedian(list(e_mean.values())))
    return PlanData(routes=routes, e_mean=e_mean, e_max=e_max, density=_hourly(con, "pedestrian_density", "persons"),
                    flow=_hourly(con, "segment_flow", "flow"), fallback_kwh=fallback,
                    allowance=realisation_allowance(con, vehicle, train_ids))


def _repair_max(e_mean: dict[str, float], e_max: dict[str, float]) -> dict[str, float]:
    """ē_max with its gaps filled: a missing or NaN ē_max becomes ē_mean x the median max/mean
    ratio of the segments that have both (at least 1), the rule the mining model uses for its
    own estimates. The model no longer writes NaN, but a table mined before that fix still
    holds it, and a NaN would poison every plan whose forecast contains the segment (a NaN cost
    makes the LP fail, and None-Opt's ``min(1, E / NaN)`` is 1: all electric)."""
    segs = list(e_mean)
    ratio = max(energy_mod.median_ratio(pd.Series([e_max.get(s, np.nan) for s in segs], dtype=float),
                                        pd.Series([e_mean[s] for s in segs], dtype=float)), 1.0)
    out = {s: v for s, v in e_max.items() if np.isfinite(v)}
    for s, m in e_mean.items():
        if s not in out:
            out[s] = m * ratio
    return out


def _hourly(con, table: str, column: str) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for s, h, v in con.execute(f"SELECT segment_id, hour, {column} FROM {table} WHERE hour BETWEEN 0 AND 23").fetchall():
        out.setdefault(s, np.zeros(24) if table == "pedestrian_density" else np.ones(24))[int(h)] = max(float(v), 0.0)
    return out


def edge_weights(con, density: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Per SUMO edge, the hourly density of the busiest segment on it (walker origins)."""
    out: dict[str, np.ndarray] = {}
    for s, e in con.execute("SELECT segment_id, sumo_edge_id FROM segment_sumo").fetchall():
        if s in density:
            out[e] = np.maximum(out.get(e, np.zeros(24)), density[s])
    return out
