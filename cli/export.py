"""CLI commands of the export stage (thin layer over pipeline.export) and the car's lookup.

``kerb vehicle lookup`` imports only typer, cli.common and pipeline.vehicle (standard library and
``cryptography``). It needs the car's public key: an unsigned, forged or foreign-key file is refused.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from cli.apps import app, vehicle_app
from cli.common import db_path, emit


@app.command("export")
def export(vehicle: str = typer.Option(..., help="Vehicle id."),
           out: str = typer.Option(..., help="Output file (a new file or an older kerb export)."),
           problem: Optional[str] = typer.Option(None, help="policy (default: the adaptive budget-safe policy, "
                                                 "planned from the mined tables) | expected | robust | flow "
                                                 "(the schedules `kerb plan` stored)."),
           key: Optional[Path] = typer.Option(None, help="Ed25519 signing key (kerb keys init); the car refuses unsigned files."),
           valid_days: float = typer.Option(30.0, help="Days until the file expires on the car."),
           budget_kwh: float = typer.Option(0.22, help="The trip's EV budget the car uses (kWh; 5 % of 4.4 kWh).")) -> None:
    """Write the vehicle's policy to a self-describing, signed file."""
    from pipeline.db import connect
    from pipeline.export.stage import export_vehicle
    from pipeline.safeio import check_id, check_target

    check_id(vehicle, "--vehicle")
    check_target(out, [str(db_path())])  # before the database is opened: --out must not be it
    con = connect(db_path())
    try:
        emit(export_vehicle(con, vehicle, out, problem, key=key, valid_days=valid_days, budget_kwh=budget_kwh))
    finally:
        con.close()


@vehicle_app.command("lookup")
def lookup(file: Path = typer.Argument(..., help="Exported schedule file."),
           public_key: Path = typer.Option(..., help="The car's provisioned public key (kerb-signing.pub)."),
           segment: str = typer.Option(..., help="The segment the car is on."),
           remaining_kwh: float = typer.Option(..., help="Remaining EV energy (kWh)."),
           hour: Optional[int] = typer.Option(None, help="Hour 0-23 (default: now, local time)."),
           state: Optional[Path] = typer.Option(None, help="The car's state file: last accepted version (updated on accept)."),
           vehicle: Optional[str] = typer.Option(None, help="This car's id (default: the state file's)."),
           network_fingerprint: Optional[str] = typer.Option(None, help="The car's map fingerprint (default: the state file's)."),
           prefix: Optional[str] = typer.Option(None, help="Segments driven since ignition, comma-separated, "
                                                "ending with --segment (default: the segment alone).")) -> None:
    """Answer the EV fraction from the exported file alone, after verifying it.

    A refused file (unsigned, forged, other key, older than accepted, expired, other vehicle
    or network) ends in one error line and exit 2; the state file is left as it was, so the
    car keeps answering from the last file it accepted.
    """
    import time

    from pipeline.carfile import load_state, save_state
    from pipeline.keys import load_public_key
    from pipeline.safeio import check_id
    from pipeline.vehicle import ScheduleFileError, VehicleSchedule

    check_id(segment, "--segment")
    pk = load_public_key(public_key)
    st = load_state(state) if state is not None else {}
    sched = VehicleSchedule.load(file, pk, state=st, vehicle_id=vehicle, network_fingerprint=network_fingerprint)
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
    if state is not None and st.get("version") != hd["version"]:
        save_state(state, hd)
    emit({"segment": segment, "remaining_kwh": remaining_kwh, "hour": h, "x": d.x, "source": d.source,
          "threshold_kwh": d.threshold_kwh, "cost_kwh": d.cost_kwh, "prefix": path or [segment],
          "kind": sched.kind, "vehicle_id": hd["vehicle_id"], "problem": hd["problem"],
          "network_fingerprint": hd["network_fingerprint"], "version": hd["version"],
          "key_id": hd["key_id"], "expires_at": hd["expires_at"]},
         lambda r: print(f"{r['x']:.6f}"))
