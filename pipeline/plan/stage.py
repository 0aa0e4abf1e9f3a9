"""The plan stage: tables ``routes``/``segment_energy``/``pedestrian_density``/``segment_flow``
-> ``schedules`` (every origin segment × hour of each vehicle), and the ``schedule show`` query.

Parallelism (Dask, see :mod:`pipeline.dask_pool`): every origin segment is solved on its own,
so with ``workers > 1`` or ``scheduler`` this process reads each vehicle's inputs, cuts its
origins into batches of :data:`ORIGIN_BATCH` (a batch is the same :class:`PlanInputs` with
only those origins), maps :func:`compute_schedule` over the batches and joins them back in
origin order; the rows are the same as planning serially.
"""

from __future__ import annotations

import math

import dataclasses
import json
import time

import numpy as np
import pandas as pd

from pipeline.constructs.schedule import PROBLEMS, ScheduleTable, SegmentData
from pipeline.dask_pool import beside_workers, check_workers, client_for, map_ordered
from pipeline.db import insert_frame, stage_run
from pipeline.errors import KerbError
from pipeline.plan.inputs import HOURS, PlanInputs, load_inputs
from pipeline.plan.schedule import compute_schedule, origin_arrays, x_closed_form
from pipeline.plan.solve import prepare, solve_prepared


def _check_problem(problem: str) -> None:
    if problem not in PROBLEMS:
        raise KerbError(f"--problem must be one of {', '.join(PROBLEMS)}, got {problem!r}")


def schedule_frame(t: ScheduleTable):
    """The ``schedules`` rows of a table as a DataFrame."""
    O = len(t.origins)
    rows = {
        "vehicle_id": [t.vehicle] * (O * HOURS), "problem": [t.problem] * (O * HOURS),
        "origin_segment_id": np.repeat(np.array(t.origins, dtype=object), HOURS),
        "hour": np.tile(np.arange(HOURS, dtype=np.int32), O),
        "a_kwh": t.a.ravel(),
        "e_kwh": t.c.ravel(),
        # Problem 2 rows also carry x(E) as breakpoints, for readers that expect them there
        "breakpoints": ([_points(a, c) for a, c in zip(t.a.ravel(), t.c.ravel())]
                        if t.problem == "robust" else [None] * (O * HOURS)),
        "origin_energy_kwh": np.repeat(t.own_energy, HOURS),
        "density_missing": t.density_missing.ravel(),
    }
    return pd.DataFrame(rows)


def _points(a: float, c: float) -> list[list[float]]:
    """Breakpoints [[E, x], ...] of ``clamp((E - a)/c, 0, 1)`` on E >= 0 (a >= 0)."""
    if c <= 0:
        return [[0.0, 1.0]]
    return [[0.0, 0.0]] + ([[float(a), 0.0]] if a > 0 else []) + [[float(a + c), 1.0]]


#: Origin segments per Dask task.
ORIGIN_BATCH = 256


def origin_batches(inp: PlanInputs, size: int = ORIGIN_BATCH) -> list[PlanInputs]:
    """``inp`` cut into parts of at most ``size`` origins (same arrays; only ``by_segment`` differs)."""
    origins = list(inp.by_segment)
    return [dataclasses.replace(inp, by_segment={o: inp.by_segment[o] for o in origins[i:i + size]})
            for i in range(0, len(origins), size)] or [inp]


def plan_on_worker(part: PlanInputs, problem: str) -> ScheduleTable:
    """One batch of origins (runs on a worker)."""
    return compute_schedule(part, problem, progress=False)


def join_tables(parts: list[ScheduleTable]) -> ScheduleTable:
    """The batches of one vehicle as one table, origins in batch order."""
    first = parts[0]
    return dataclasses.replace(
        first, origins=[o for t in parts for o in t.origins], a=np.concatenate([t.a for t in parts]),
        c=np.concatenate([t.c for t in parts]), own_energy=np.concatenate([t.own_energy for t in parts]),
        density_missing=np.concatenate([t.density_missing for t in parts]))


def _tables(con, vehicles: list[str], problem: str, energy: str, client):
    """(vehicle, inputs, table, seconds) per vehicle, serially or on the cluster."""
    if client is None:
        for v in vehicles:
            t0 = time.perf_counter()
            inp = load_inputs(con, v, energy)
            yield v, inp, compute_schedule(inp, problem), time.perf_counter() - t0
        return
    inputs = {v: load_inputs(con, v, energy) for v in vehicles}
    tasks = [(v, part) for v in vehicles for part in origin_batches(inputs[v])]
    # Ahead of queued tasks: the nightly's policy tasks are on the cluster while it plans.
    res, secs = map_ordered(client, plan_on_worker, [p for _, p in tasks], problem, desc=f"plan ({problem})",
                            priority=1)
    for v in vehicles:
        parts = [t for (tv, _), t in zip(tasks, res) if tv == v]
        yield v, inputs[v], join_tables(parts), secs / max(len(vehicles), 1)


def plan(con, vehicle: str | None = None, problem: str = "expected", energy: str = "mean",
         vehicles: list[str] | None = None, workers: int = 1, scheduler: str | None = None) -> dict:
    """Compute and store the schedules of one vehicle (default: every vehicle with routes).

    Parameters
    ----------
    con : duckdb.DuckDBPyConnection
    vehicle : str, optional
    problem : {"expected", "robust", "flow"}
    energy : {"mean", "max"}
    vehicles : list of str, optional
        These vehicles (the nightly's changed ones); overrides ``vehicle``.
    workers : int
        > 1: origin batches are solved on a Dask LocalCluster of this many processes.
    scheduler : str, optional
        Address of an existing Dask scheduler (overrides ``workers``).

    Returns
    -------
    dict
        Per-vehicle counts, gaps filled (missing density/flow/energy) and wall time.
    """
    _check_problem(problem)
    check_workers(workers)
    if vehicles is not None:
        vehicles = list(vehicles)
    elif vehicle is None:
        vehicles = [v for (v,) in con.execute("SELECT DISTINCT vehicle_id FROM routes ORDER BY 1").fetchall()]
        if not vehicles:
            raise KerbError("table 'routes' is empty: run `kerb mine` first")
    else:
        vehicles = [vehicle]
    out = {"problem": problem, "energy": energy, "vehicles": {}, "rows": 0}
    params = {"vehicle": vehicle, "vehicles": vehicles if vehicle is None else None, "problem": problem,
              "energy": energy, "workers": workers, "scheduler": scheduler}
    with client_for(workers, scheduler) as client, beside_workers(con, workers, scheduler), \
            stage_run(con, "plan", params) as rec:
        for v, inp, table, secs in _tables(con, vehicles, problem, energy, client):
            df = schedule_frame(table)
            con.execute("DELETE FROM schedules WHERE vehicle_id = ? AND problem = ?", [v, problem])
            insert_frame(con, "schedules", df,
                         ["vehicle_id", "problem", "origin_segment_id", "hour", "a_kwh", "e_kwh", "breakpoints",
                          "run_id", "origin_energy_kwh", "energy", "density_missing", "inputs"],
                         "vehicle_id, problem, origin_segment_id, hour, a_kwh, e_kwh, breakpoints::DOUBLE[][], ?, "
                         "origin_energy_kwh, ?, density_missing, ?",
                         params=[rec.run_id, energy, json.dumps(table.lineage, sort_keys=True)])
            rec.rows_in += len(inp.routes)
            rec.rows_out += len(df)
            out["rows"] += len(df)
            out["vehicles"][v] = dict(table.lineage, origins=len(table.origins), rows=len(df), seconds=round(secs, 3))
        rec.message = f"{len(vehicles)} vehicle(s), {problem}, {energy}: {out['rows']} rows"
    out["workers"], out["scheduler"] = (workers if scheduler is None else None), scheduler
    return out


def schedule_show(con, vehicle: str, segment: str, budget: float, hour: int,
                  problem: str | None = None, energy: str = "mean") -> dict:
    """The EV fraction on ``segment`` now (from ``schedules``) and the full plan along the likely routes.

    The planned fractions come from solving the problem afresh on ``segment`` with budget E
    (the same tables, the same solver); ``x_now`` from the stored schedule must agree with it.
    """
    if not 0 <= hour < HOURS:
        raise KerbError(f"--hour must be 0..23, got {hour}")
    if not math.isfinite(budget):
        raise KerbError(f"--budget-kwh must be a finite number of kWh, got {budget}")
    q = "SELECT problem, a_kwh, e_kwh, breakpoints, energy, density_missing FROM schedules " \
        "WHERE vehicle_id = ? AND origin_segment_id = ? AND hour = ?"
    args = [vehicle, segment, hour]
    if problem:
        _check_problem(problem)
        q += " AND problem = ?"
        args.append(problem)
    q += " ORDER BY CASE problem WHEN 'expected' THEN 0 WHEN 'flow' THEN 1 ELSE 2 END LIMIT 1"
    row = con.execute(q, args).fetchone()
    if row is None:
        raise KerbError(f"no schedule for vehicle {vehicle!r} on segment {segment!r} at hour {hour}"
                        f"{' for ' + problem if problem else ''} (run `kerb plan` first)")
    problem, a, c, _, energy, dmiss = row
    x_now = x_closed_form(a, c, budget)

    inp = load_inputs(con, vehicle, energy or "mean")
    routes = tuple(inp.routes_through(segment))
    segs = {s: SegmentData(float(inp.energy[k]), float(inp.density[hour, k]), float(inp.flow[hour, k]))
            for s, k in inp.index.items()}
    pr = prepare(problem, segment, budget, routes, segs, frozenset())
    status, x, obj = solve_prepared(pr)
    xs = dict(zip(pr.seg_ids, x.tolist()))
    total = sum(r.count for r in routes)
    planned = [{"route_id": r.route_id, "probability": r.count / total,
                "segments": [{"segment": s, "x": xs[s]} for s in r.segments[r.segments.index(segment):]]}
               for r in sorted(routes, key=lambda r: -r.count)]
    return {"vehicle": vehicle, "segment": segment, "hour": hour, "budget_kwh": budget, "problem": problem,
            "energy": energy, "x": x_now, "x_resolved": xs.get(segment), "density_missing": bool(dmiss),
            "expected_energy_kwh": float(pr.cost @ x), "planned": planned}
