"""What validation reads: held-out trips, and the planner's knowledge built without them.

Split by time: the newest K matched trips of the vehicle are held out (at most half of its
trips, so that something is left to learn from); the route store and ē_s the online planner
uses are rebuilt from the older trips only by the planner's one builder
(:func:`pipeline.plan.knowledge.from_trips`, the mining stage's own functions), so a held-out
trip never predicts itself. Densities and
flows are the tables as mined (they describe the city, not the driver).
"""

from __future__ import annotations


import numpy as np
import pandas as pd

from pipeline.errors import KerbError
from pipeline.mine.routes import driven_trips
from pipeline.network.sumo_route import end_fractions, route_for_segments
from pipeline.plan.knowledge import PlanKnowledge as PlanData
from pipeline.plan.knowledge import from_trips, utc_hour, whole_trips
from pipeline.validate.replay import HeldOutTrip

#: Trip id prefix of the stored routes replayed besides the held-out trips (``route:<k>:<id>``).
ROUTE_PREFIX = "route:"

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
    """SUMO routes of the held-out trips (pieces of one trip joined in time order), each the
    trip's own matched segments from where its first one was entered to where its last one was
    left (:func:`pipeline.network.sumo_route.route_for_segments`); trips whose route SUMO cannot
    drive are returned as skipped, with the reason."""
    out, skipped = [], []
    for trip in whole_trips(pieces):
        tid, segs = trip.trip_id, trip.segments
        route = route_for_segments(con, segs, *end_fractions(con, tid, segs))
        if len(route.edges) < 1:
            skipped.append({"trip_id": tid, "reason": "no SUMO edges for its segments"})
            continue
        out.append(HeldOutTrip(tid, segs, route.edges, utc_hour(trip.t_start), trip.t_start,
                               depart_pos=route.depart_pos, arrival_pos=route.arrival_pos, route=route))
    return out, skipped


def plan_data(con, vehicle: str, train) -> PlanData:
    """The planner's knowledge from the training trips only (the shared builder,
    :func:`pipeline.plan.knowledge.from_trips`: route store, ē_s, Robust's realisation allowance,
    the first-order Markov model; d_s and f_s per hour, one rule for the gaps)."""
    return from_trips(con, vehicle, train)


def edge_weights(con, density: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Per SUMO edge, the hourly density of the busiest segment on it (walker origins)."""
    out: dict[str, np.ndarray] = {}
    for s, e in con.execute("SELECT segment_id, sumo_edge_id FROM segment_sumo").fetchall():
        if s in density:
            out[e] = np.maximum(out.get(e, np.zeros(24)), density[s])
    return out
