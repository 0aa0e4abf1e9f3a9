"""CLI commands of the export stage (thin layer over pipeline.export) and the car's lookup.

``kerb vehicle lookup`` imports only typer, cli.common and pipeline.vehicle (standard library).
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from cli.apps import app, vehicle_app
from cli.common import db_path, emit


@app.command("export")
def export(vehicle: str = typer.Option(..., help="Vehicle id."),
           out: Path = typer.Option(..., help="Output file."),
           problem: Optional[str] = typer.Option(None, help="Needed when several problems were planned.")) -> None:
    """Write the vehicle's schedule table to a self-describing, checksummed file."""
    from pipeline.db import connect
    from pipeline.export import export_vehicle

    con = connect(db_path())
    try:
        emit(export_vehicle(con, vehicle, out, problem))
    finally:
        con.close()


@vehicle_app.command("lookup")
def lookup(file: Path = typer.Argument(..., help="Exported schedule file."),
           segment: str = typer.Option(..., help="The segment the car is on."),
           remaining_kwh: float = typer.Option(..., help="Remaining EV energy (kWh)."),
           hour: Optional[int] = typer.Option(None, help="Hour 0-23 (default: now, local time).")) -> None:
    """Answer the EV fraction from the exported file alone."""
    import time

    from pipeline.vehicle import VehicleSchedule

    sched = VehicleSchedule.load(file)
    h = time.localtime().tm_hour if hour is None else hour
    x = sched.x(segment, remaining_kwh, h)
    hd = sched.header
    emit({"segment": segment, "remaining_kwh": remaining_kwh, "hour": h, "x": x, "vehicle_id": hd["vehicle_id"],
          "problem": hd["problem"], "network_fingerprint": hd["network_fingerprint"]},
         lambda r: print(f"{r['x']:.6f}"))
