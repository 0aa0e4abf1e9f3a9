"""CLI commands of the plan stage (thin layer over pipeline.plan)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from cli.apps import app, schedule_app
from cli.common import db_path, emit


def _show_solution(r: dict) -> None:
    print(f"status     {r['status']}")
    if r.get("objective") is not None:
        print(f"objective  {r['objective']:.6g}")
    if r.get("message"):
        print(f"message    {r['message']}")
    x = r.get("x") or {}
    groups = x if x and isinstance(next(iter(x.values())), dict) else {"": x}
    for g, xs in groups.items():
        probs = r["probabilities"].get(g, {}) if g else r["probabilities"]
        print(f"\n{'group ' + g if g else 'segment'}")
        for s, v in xs.items():
            print(f"  {s:<24} x={v:.4f}  p={probs.get(s, 0):.4f}")
    if r.get("pollutant_units"):
        print("\npollutant units")
        for s, u in r["pollutant_units"].items():
            print(f"  {s:<24} {u:.6g}")


@app.command("solve")
def solve(instance: Path = typer.Argument(..., help="Instance JSON (format in INTERFACE.md)."),
          solver: str = typer.Option("exact", help="Problems 1/3: exact (knapsack) or highs.")) -> None:
    """Solve one stand-alone instance (Problems 1-3, green zones, fleets with pollutant caps)."""
    from pipeline.errors import KerbError
    from pipeline.plan.instance import load_instance
    from pipeline.plan.solve import solve_instance

    if solver not in ("exact", "highs"):
        raise KerbError(f"--solver must be exact or highs, got {solver!r}")
    emit(solve_instance(load_instance(instance), solver).as_dict(), _show_solution)


@app.command("plan")
def plan(vehicle: Optional[str] = typer.Option(None, help="Vehicle id (default: every vehicle with routes)."),
         problem: str = typer.Option("expected", help="expected (Problem 1) | robust (2) | flow (3)."),
         energy: str = typer.Option("mean", help="mean (Average-Forecast) | max (Max-Forecast)."),
         workers: int = typer.Option(1, "--workers", min=1, help="Dask worker processes for the origin batches; 1 = serial."),
         scheduler: Optional[str] = typer.Option(None, "--scheduler", help="Address of an existing Dask scheduler (tcp://host:8786).")) -> None:
    """Precompute schedules for every origin segment x hour."""
    from pipeline.db import connect
    from pipeline.plan.stage import plan as run_plan

    con = connect(db_path())
    try:
        emit(run_plan(con, vehicle, problem, energy, workers=workers, scheduler=scheduler), _show_plan)
    finally:
        con.close()


def _show_plan(r: dict) -> None:
    print(f"planned {r['problem']} ({r['energy']} energy): {r['rows']} schedule rows")
    for v, s in r["vehicles"].items():
        print(f"  {v}: {s['origins']} origins x 24 h from {s['routes']} routes in {s['seconds']} s; filled gaps: "
              f"{s['missing_density_segment_hours']} segment-hours without density (0 persons), "
              f"{s['missing_flow_segment_hours']} without flow (1), {s['missing_energy_segments']} segments "
              "without energy (vehicle median)")


def _show_schedule(r: dict) -> None:
    print(f"{r['vehicle']} on {r['segment']} at {r['hour']:02d}h with {r['budget_kwh']} kWh ({r['problem']}): "
          f"x = {r['x']:.4f}{'  (no density for this hour: 0 persons used)' if r['density_missing'] else ''}")
    for route in r["planned"]:
        print(f"\nroute {route['route_id']} (p={route['probability']:.3f})")
        for s in route["segments"]:
            print(f"  {s['segment']:<28} x={s['x']:.4f}")


@schedule_app.command("show")
def show(vehicle: str = typer.Option(..., help="Vehicle id."),
         segment: str = typer.Option(..., help="The segment the car is on."),
         budget_kwh: float = typer.Option(..., help="Remaining EV energy (kWh)."),
         hour: Optional[int] = typer.Option(None, help="Hour 0-23 (default: now)."),
         problem: Optional[str] = typer.Option(None, help="Which planned problem (default: the one planned).")) -> None:
    """The EV fraction for SEGMENT now, and the planned fractions along the likely routes."""
    import time

    from pipeline.db import connect
    from pipeline.plan.stage import schedule_show

    con = connect(db_path(), read_only=True)
    try:
        h = time.localtime().tm_hour if hour is None else hour
        emit(schedule_show(con, vehicle, segment, budget_kwh, h, problem), _show_schedule)
    finally:
        con.close()
