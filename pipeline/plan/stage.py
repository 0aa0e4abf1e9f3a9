"""The plan stage: tables ``routes``/``segment_energy``/``pedestrian_density``/``segment_flow``
-> ``schedules`` (every origin segment × hour of each vehicle), and the ``schedule show`` query."""

from __future__ import annotations

import json
import time

import numpy as np

from pipeline.constructs.instance import PROBLEMS, ScheduleTable
from pipeline.db import stage_run
from pipeline.errors import KerbError
from pipeline.plan.inputs import HOURS, load_inputs
from pipeline.plan.schedule import compute_schedule, origin_arrays, x_closed_form


def _check_problem(problem: str) -> None:
    if problem not in PROBLEMS:
        raise KerbError(f"--problem must be one of {', '.join(PROBLEMS)}, got {problem!r}")


def schedule_frame(t: ScheduleTable):
    """The ``schedules`` rows of a table as a DataFrame."""
    import pandas as pd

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


def plan(con, vehicle: str | None = None, problem: str = "expected", energy: str = "mean") -> dict:
    """Compute and store the schedules of one vehicle (default: every vehicle with routes).

    Parameters
    ----------
    con : duckdb.DuckDBPyConnection
    vehicle : str, optional
    problem : {"expected", "robust", "flow"}
    energy : {"mean", "max"}

    Returns
    -------
    dict
        Per-vehicle counts, gaps filled (missing density/flow/energy) and wall time.
    """
    _check_problem(problem)
    if vehicle is None:
        vehicles = [v for (v,) in con.execute("SELECT DISTINCT vehicle_id FROM routes ORDER BY 1").fetchall()]
        if not vehicles:
            raise KerbError("table 'routes' is empty: run `kerb mine` first")
    else:
        vehicles = [vehicle]
    out = {"problem": problem, "energy": energy, "vehicles": {}, "rows": 0}
    with stage_run(con, "plan", {"vehicle": vehicle, "problem": problem, "energy": energy}) as rec:
        for v in vehicles:
            t0 = time.perf_counter()
            inp = load_inputs(con, v, energy)
            table = compute_schedule(inp, problem)
            df = schedule_frame(table)
            con.execute("DELETE FROM schedules WHERE vehicle_id = ? AND problem = ?", [v, problem])
            con.register("_sched_df", df)
            con.execute(
                "INSERT INTO schedules (vehicle_id, problem, origin_segment_id, hour, a_kwh, e_kwh, breakpoints,"
                " run_id, origin_energy_kwh, energy, density_missing, inputs) "
                "SELECT vehicle_id, problem, origin_segment_id, hour, a_kwh, e_kwh, breakpoints::DOUBLE[][], ?, "
                "origin_energy_kwh, ?, density_missing, ? FROM _sched_df",
                [rec.run_id, energy, json.dumps(table.lineage, sort_keys=True)])
            con.unregister("_sched_df")
            rec.rows_in += len(inp.routes)
            rec.rows_out += len(df)
            out["rows"] += len(df)
            out["vehicles"][v] = dict(table.lineage, origins=len(table.origins), rows=len(df),
                                      seconds=round(time.perf_counter() - t0, 3))
        rec.message = f"{len(vehicles)} vehicle(s), {problem}, {energy}: {out['rows']} rows"
    return out


def schedule_show(con, vehicle: str, segment: str, budget: float, hour: int,
                  problem: str | None = None, energy: str = "mean") -> dict:
    """The EV fraction on ``segment`` now (from ``schedules``) and the full plan along the likely routes.

    The planned fractions come from solving the problem afresh on ``segment`` with budget E
    (the same tables, the same solver); ``x_now`` from the stored schedule must agree with it.
    """
    if not 0 <= hour < HOURS:
        raise KerbError(f"--hour must be 0..23, got {hour}")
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
    from pipeline.constructs.instance import SegmentData
    from pipeline.plan.solve import prepare, solve_prepared
    from pipeline.constructs.instance import Route

    inp = load_inputs(con, vehicle, energy or "mean")
    routes = tuple(Route(r, s, n) for r, s, n in inp.routes_through(segment))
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
