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
           problem: Optional[str] = typer.Option(None, help="policy (default: the adaptive budget-safe policy, "
                                                 "planned from the mined tables) | expected | robust | flow "
                                                 "(the schedules `kerb plan` stored).")) -> None:
    """Write the vehicle's policy to a self-describing, checksummed file."""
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
           hour: Optional[int] = typer.Option(None, help="Hour 0-23 (default: now, local time)."),
           prefix: Optional[str] = typer.Option(None, help="Segments driven since ignition, comma-separated, "
                                                "ending with --segment (default: the segment alone).")) -> None:
    """Answer the EV fraction from the exported file alone."""
    import time

    from pipeline.vehicle import ScheduleFileError, VehicleSchedule

    sched = VehicleSchedule.load(file)
    h = time.localtime().tm_hour if hour is None else hour
    path = [s.strip() for s in prefix.split(",")] if prefix else None
    if path is not None and (not all(path) or path[-1] != segment):
        raise ScheduleFileError(f"--prefix {prefix!r}: must be comma-separated segment ids ending with "
                                f"--segment {segment!r}")
    if path is None:
        d = sched.decision(segment, remaining_kwh, h)
        if d.source == "unknown":  # the old contract: a segment the file does not know is an error
            sched.x(segment, remaining_kwh, h)
    else:
        d = sched.decision(segment, remaining_kwh, h, path)
    hd = sched.header
    emit({"segment": segment, "remaining_kwh": remaining_kwh, "hour": h, "x": d.x, "source": d.source,
          "threshold_kwh": d.threshold_kwh, "cost_kwh": d.cost_kwh, "prefix": path or [segment],
          "kind": sched.kind, "vehicle_id": hd["vehicle_id"], "problem": hd["problem"],
          "network_fingerprint": hd["network_fingerprint"]},
         lambda r: print(f"{r['x']:.6f}"))
