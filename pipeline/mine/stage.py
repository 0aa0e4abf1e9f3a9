"""The mine stage: from matched trips and decoded signals to everything the planner reads.

Per vehicle: the bounded route store (``routes``), the Markov transitions of order k
(``transitions``), the electric energy statistics (``segment_energy``) and the petrol-mode
exhaust of the segments (``segment_exhaust``, :mod:`pipeline.mine.exhaust`); for the fleet:
relative flows (``segment_flow``, source ``fleet``). Every table is recomputed from
``matched_segments`` / ``can_signals`` in one stage run, so a rerun gives the same rows and
a killed run leaves the previous result in place.

Parallelism (Dask, see :mod:`pipeline.dask_pool`): vehicles are independent. With
``workers > 1`` or ``scheduler`` this process reads each vehicle's matched segments and
decoded signals (Arrow tables) and ships them with the network's segments to a worker;
the worker loads them into a private in-memory DuckDB with the same schema and runs the
very same per-vehicle code (:func:`mine_vehicle`), then returns that vehicle's ``routes``,
``transitions`` and ``segment_energy`` rows, which this process writes as they arrive (the
largest vehicles are submitted first).
The tables are the same as mining serially (tested: checksums of 1 vs 2 workers and of
serial vs Dask).
"""

from __future__ import annotations

import time

import duckdb

from pipeline.dask_pool import beside_workers, check_workers, client_for, from_wire, iter_ordered, private_db, to_wire
from pipeline.db import insert_frame, stage_run
from pipeline.errors import KerbError
from pipeline.mine import energy, exhaust, flow, markov, routes
from pipeline.progress import track

#: Tables mine_vehicle reads (its vehicle's rows) and writes.
_READS = ("matched_segments", "can_signals")
_WRITES = ("routes", "transitions", "segment_energy", "segment_exhaust")


def vehicles_with_trips(con: duckdb.DuckDBPyConnection) -> list[str]:
    """Vehicles that have matched segments, sorted."""
    return [r[0] for r in con.execute("SELECT DISTINCT vehicle_id FROM matched_segments ORDER BY 1").fetchall()]


def mine_vehicle(con: duckdb.DuckDBPyConnection, v: str, capacity: int, order: int, min_fraction: float) -> dict:
    """Replace one vehicle's routes, transitions and segment energy (inside the caller's transaction)."""
    trips = list(routes.driven_trips(con, v, min_fraction))
    store = routes.build_store(trips, capacity)
    model = markov.MarkovModel(markov.count_transitions((t.segments for t in trips), order), order)
    return {
        "trips": len(trips),
        "routes": routes.write_routes(con, v, store),
        "routes_evicted": store.evicted,
        "transitions": markov.write_transitions(con, v, model),
        "routes_bytes": markov.storage_bytes(routes=store.routes()),
        "markov_bytes": markov.storage_bytes(transitions=model.rows()),
        "energy": energy.segment_energy(con, v),
        "exhaust": exhaust.segment_exhaust(con, v),
    }


#: The ``can_signals`` columns the per-vehicle code reads (:func:`pipeline.mine.energy.hv_signals`,
#: ``pipeline.mine.exhaust._signals``; the planning knowledge reads them through the same two).
#: A worker gets only these: the rest (``file_sha256``, 64 characters a row, ``trip_id``, ...) was
#: two thirds of the ~20 MB a vehicle-quarter shipped, twice a batch (mine, then export).
SIGNAL_COLUMNS = ("vehicle_id", "t", "speed_kmh", "engine_running", "ev_mode", "hv_power_kw", "hv_voltage_v",
                  "hv_current_a", "fuel_rate_lph")


def vehicle_table(con: duckdb.DuckDBPyConnection, table: str, vehicle: str) -> bytes:
    """The rows of ``vehicle`` in ``table`` for a worker (Arrow IPC; ``can_signals``: :data:`SIGNAL_COLUMNS`)."""
    cols = ", ".join(SIGNAL_COLUMNS) if table == "can_signals" else "*"
    return to_wire(con.execute(f"SELECT {cols} FROM {table} WHERE vehicle_id = ?", [vehicle]).to_arrow_table())


def _vehicle_inputs(con: duckdb.DuckDBPyConnection, v: str) -> tuple:
    """(vehicle, {table: Arrow rows of v}) — what a worker needs besides the segments."""
    return v, {t: vehicle_table(con, t, v) for t in _READS}


def mine_on_worker(task: tuple, segments, capacity: int, order: int, min_fraction: float) -> tuple:
    """Run :func:`mine_vehicle` on a worker, against a private in-memory copy of its inputs.

    Returns
    -------
    (dict, dict)
        The facts, and ``{table: Arrow rows}`` of the tables written.
    """
    v, tables = task
    con = private_db(dict(tables, segments=segments))
    try:
        facts = mine_vehicle(con, v, capacity, order, min_fraction)
        return facts, {t: to_wire(con.execute(f"SELECT * FROM {t}").to_arrow_table()) for t in _WRITES}
    finally:
        con.close()


def _store(con: duckdb.DuckDBPyConnection, v: str, rows: dict) -> None:
    for t in _WRITES:
        con.execute(f"DELETE FROM {t} WHERE vehicle_id = ?", [v])
        table = from_wire(rows[t])
        if table.num_rows:
            insert_frame(con, t, table, by_name=True)


def mine(con: duckdb.DuckDBPyConnection, vehicle: str | None = None, capacity: int = routes.DEFAULT_CAPACITY,
         order: int = 1, min_fraction: float = routes.DEFAULT_MIN_FRACTION, flow_edgedata=None,
         vehicles: list[str] | None = None, workers: int = 1, scheduler: str | None = None) -> dict:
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
    vehicles : list of str, optional
        Only these vehicles (the nightly's changed ones); overrides ``vehicle``.
    workers : int
        > 1: vehicles are mined on a Dask LocalCluster of this many processes.
    scheduler : str, optional
        Address of an existing Dask scheduler (overrides ``workers``).

    Returns
    -------
    dict
        vehicles, trips, routes, routes_evicted, transitions, storage bytes of both models,
        energy and flow facts, workers/scheduler and ``mine_s`` (time in the per-vehicle work).
    """
    if capacity < 1:
        raise KerbError(f"--capacity must be at least 1 (got {capacity})")
    if order < 1:
        raise KerbError(f"--order must be at least 1 (got {order})")
    check_workers(workers)
    known = vehicles_with_trips(con)
    todo = list(vehicles) if vehicles is not None else [vehicle] if vehicle else known
    for v in todo:
        if v not in known:
            raise KerbError(f"vehicle {v!r} has no matched trips (run `kerb match` first)")
    out = {"vehicles": len(todo), "trips": 0, "routes": 0, "routes_evicted": 0, "transitions": 0,
           "routes_bytes": 0, "markov_bytes": 0, "energy": {}}
    params = {"vehicle": vehicle, "vehicles": vehicles, "capacity": capacity, "order": order,
              "min_fraction": min_fraction, "flow_edgedata": str(flow_edgedata) if flow_edgedata else None,
              "workers": workers, "scheduler": scheduler}
    sumo_flow = flow.edgedata_counts(con, flow_edgedata) if flow_edgedata else None
    # One vehicle: nothing to spread, and shipping its rows costs more than mining them here.
    serial = len(todo) <= 1
    with client_for(1 if serial else workers, None if serial else scheduler) as client, \
            beside_workers(con, 1 if serial else workers, scheduler), stage_run(con, "mine", params) as rec:
        if client is None:
            t0 = time.perf_counter()
            results = [(v, mine_vehicle(con, v, capacity, order, min_fraction)) for v in track(todo, "mining vehicles")]
            out["mine_s"] = round(time.perf_counter() - t0, 3)
        else:
            t0 = time.perf_counter()
            segs = to_wire(con.execute("SELECT * FROM segments").to_arrow_table())
            # Largest first, so that no long vehicle starts last; each result is stored while
            # the workers mine the next ones.
            size = dict(con.execute("SELECT vehicle_id, count(*) FROM matched_segments GROUP BY ALL").fetchall())
            big_first = sorted(todo, key=lambda v: -size.get(v, 0))
            res = iter_ordered(client, mine_on_worker, (_vehicle_inputs(con, v) for v in big_first), capacity, order,
                               min_fraction, desc="mining vehicles", broadcast=(segs,), total=len(todo))
            facts_of = {}
            for v, (facts, rows) in zip(big_first, res):
                _store(con, v, rows)
                facts_of[v] = facts
            results = [(v, facts_of[v]) for v in todo]
            out["mine_s"] = round(time.perf_counter() - t0, 3)
        for v, facts in results:
            for k in ("trips", "routes", "routes_evicted", "transitions", "routes_bytes", "markov_bytes"):
                out[k] += facts[k]
            out["energy"][v] = facts["energy"]
            out.setdefault("exhaust", {})[v] = facts["exhaust"]
        if sumo_flow is not None:
            counts, unknown = sumo_flow
            out["flow_edgedata_rows"] = flow.write_flow(con, flow.relative(counts), "edgedata")
            out["flow_edgedata_unknown_edges"] = len(unknown)
        out.update(flow.fleet_flow(con))
        rec.rows_in = out["trips"]
        rec.rows_out = out["routes"] + out["transitions"] + out["flow_rows"] + sum(
            e["segments_observed"] + e["segments_model"] for e in out["energy"].values())
        rec.message = f"{out['vehicles']} vehicles, {out['routes']} routes, {out['transitions']} transitions"
    out["workers"], out["scheduler"] = (workers if scheduler is None else None), scheduler
    return out
