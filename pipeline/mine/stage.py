"""The mine stage: from matched trips and decoded signals to everything the planner reads.

Per vehicle: the bounded route store (``routes``), the Markov transitions of order k
(``transitions``) and the electric energy statistics (``segment_energy``); for the fleet:
relative flows (``segment_flow``, source ``fleet``). Every table is recomputed from
``matched_segments`` / ``can_signals`` in one stage run, so a rerun gives the same rows and
a killed run leaves the previous result in place.
"""

from __future__ import annotations

import duckdb

from pipeline.db import stage_run
from pipeline.errors import KerbError
from pipeline.mine import energy, flow, markov, routes
from pipeline.progress import track


def vehicles_with_trips(con: duckdb.DuckDBPyConnection) -> list[str]:
    """Vehicles that have matched segments, sorted."""
    return [r[0] for r in con.execute("SELECT DISTINCT vehicle_id FROM matched_segments ORDER BY 1").fetchall()]


def mine(con: duckdb.DuckDBPyConnection, vehicle: str | None = None, capacity: int = routes.DEFAULT_CAPACITY,
         order: int = 1, min_fraction: float = routes.DEFAULT_MIN_FRACTION, flow_edgedata=None) -> dict:
    """Mine routes, transitions, segment energy and fleet flows.

    Parameters
    ----------
    con : duckdb.DuckDBPyConnection
    vehicle : str, optional
        Only this vehicle (flows are always for the whole fleet).
    capacity : int
        Route store size per vehicle (the paper's 100).
    order : int
        Markov order k (back-off to lower orders is stored too).
    min_fraction : float
        Partly covered end segments below this fraction are trimmed from routes.
    flow_edgedata : path, optional
        SUMO edgeData XML of vehicle counts: relative flows from it (source ``edgedata``)
        take precedence over the fleet's own counts.

    Returns
    -------
    dict
        vehicles, trips, routes, routes_evicted, transitions, storage bytes of both models,
        energy and flow facts.
    """
    if capacity < 1:
        raise KerbError(f"--capacity must be at least 1 (got {capacity})")
    if order < 1:
        raise KerbError(f"--order must be at least 1 (got {order})")
    known = vehicles_with_trips(con)
    if vehicle is not None and vehicle not in known:
        raise KerbError(f"vehicle {vehicle!r} has no matched trips (run `kerb match` first)")
    todo = [vehicle] if vehicle else known
    out = {"vehicles": len(todo), "trips": 0, "routes": 0, "routes_evicted": 0, "transitions": 0,
           "routes_bytes": 0, "markov_bytes": 0, "energy": {}}
    params = {"vehicle": vehicle, "capacity": capacity, "order": order, "min_fraction": min_fraction,
              "flow_edgedata": str(flow_edgedata) if flow_edgedata else None}
    sumo_flow = flow.edgedata_counts(con, flow_edgedata) if flow_edgedata else None
    with stage_run(con, "mine", params) as rec:
        for v in track(todo, "mining vehicles"):
            trips = list(routes.driven_trips(con, v, min_fraction))
            store = routes.build_store(trips, capacity)
            model = markov.MarkovModel(markov.count_transitions((t.segments for t in trips), order), order)
            out["trips"] += len(trips)
            out["routes"] += routes.write_routes(con, v, store)
            out["routes_evicted"] += store.evicted
            out["transitions"] += markov.write_transitions(con, v, model)
            out["routes_bytes"] += markov.storage_bytes(routes=store.as_tuples())
            out["markov_bytes"] += markov.storage_bytes(transitions=model.rows())
            out["energy"][v] = energy.segment_energy(con, v)
        if sumo_flow is not None:
            counts, unknown = sumo_flow
            out["flow_edgedata_rows"] = flow.write_flow(con, flow.relative(counts), "edgedata")
            out["flow_edgedata_unknown_edges"] = len(unknown)
        out.update(flow.fleet_flow(con))
        rec.rows_in = out["trips"]
        rec.rows_out = out["routes"] + out["transitions"] + out["flow_rows"] + sum(
            e["segments_observed"] + e["segments_model"] for e in out["energy"].values())
        rec.message = f"{out['vehicles']} vehicles, {out['routes']} routes, {out['transitions']} transitions"
    return out
