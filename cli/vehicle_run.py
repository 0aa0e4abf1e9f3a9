"""``kerb vehicle run``: the car-side loop on the export alone (thin layer over pipeline.car).

Imports no DuckDB, pandas or numpy: what runs here is what would run on the car.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Optional

import typer

from cli.apps import vehicle_app
from cli.common import fail


@vehicle_app.command("run")
def run(file: Path = typer.Argument(..., help="Exported schedule file."),
        public_key: Path = typer.Option(..., "--public-key", help="The car's provisioned public key (kerb-signing.pub)."),
        state: Optional[Path] = typer.Option(None, help="The car's state file (last accepted export version)."),
        gps: str = typer.Option(..., help="NMEA 0183, gpsd JSON or kerb GPS CSV: a file, '-', a FIFO, a serial "
                                          "device or a pyserial URL (loop://, socket://127.0.0.1:PORT)."),
        can: Optional[str] = typer.Option(None, help="candump log (file, '-' or FIFO) with the battery frames."),
        dbc: Optional[Path] = typer.Option(None, help="DBC of the CAN bus."),
        signals: Optional[Path] = typer.Option(None, help="Signal map (TOML) naming the DBC's signals."),
        energy: Optional[str] = typer.Option(None, help="Plain energy feed: CSV t,energy_used_kwh (instead of CAN)."),
        obd: Optional[str] = typer.Option(None, help="Polled OBD-II log (time,header,pid,data as kerb ingest obd reads; "
                                                     "file, '-' or FIFO) with the pack current and voltage PIDs."),
        pids: Optional[Path] = typer.Option(None, help="PID table CSV for --obd (e.g. the Prius Gen III table)."),
        budget_kwh: Optional[float] = typer.Option(None, help="Trip budget (kWh), overriding the export's "
                                                               "(kerb export --budget-kwh; files without one: 0.22)."),
        out: Optional[str] = typer.Option(None, help="'-' (stdout), unix:PATH or tcp:127.0.0.1:PORT."),
        realtime: bool = typer.Option(False, help="Replay recorded files at their timestamps' pace."),
        stale_gps_s: float = typer.Option(10.0, help="No fix for this long: hybrid, reason stale_gps."),
        step_s: float = typer.Option(1.0, help="Look-ahead step: the GPS stream's fix interval (s)."),
        trace: bool = typer.Option(False, help="Each decision also lists the segment decisions adopted on that fix, "
                                               "with when and how they were asked (\"asked\": [[segment, x, "
                                               "energy_left_kwh, t_asked, look_ahead, prefix], ...])."),
        ) -> None:
    """The car-side loop: one JSON decision line per GPS fix (and per stale-GPS event)."""
    from pipeline.car.loop import SinkError, open_sink
    from pipeline.car.loop import run as run_loop
    from pipeline.car.runtime import RuntimeConfig
    from pipeline.car.session import open_session
    from pipeline.car.streams import SourceError

    if stale_gps_s <= 0 or step_s <= 0:
        fail("--stale-gps-s and --step-s must be > 0")
    if budget_kwh is not None and not budget_kwh >= 0:
        fail(f"--budget-kwh must be a non-negative number of kWh, got {budget_kwh}")
    if can and not dbc:
        fail("--can needs --dbc (and usually --signals)")
    if obd and not pids:
        fail("--obd needs --pids (the PID table CSV)")
    if sum(map(bool, (can, obd, energy))) > 1:
        fail("give one battery source: --can, --obd or --energy")
    try:
        write = open_sink(out)
    except SinkError as e:
        fail(str(e))
    try:
        sess = open_session(file, gps, public_key=public_key, state=state, can=can, dbc=dbc, signals=signals,
                            energy=energy, obd=obd, pids=pids, budget_kwh=budget_kwh,
                            config=RuntimeConfig(stale_gps_s=stale_gps_s, step_s=step_s, trace=trace))
    except SourceError as e:
        fail(str(e))
    for w in sess.warnings:
        sys.stderr.write(f"kerb: warning: {w}\n")
    try:
        stats = run_loop(sess.runtime, sess.fixes, sess.readings, write, live=sess.live, realtime=realtime)
    except (BrokenPipeError, ConnectionError) as e:
        fail(f"the decision stream's reader went away ({e})", 3)
    except KeyboardInterrupt:
        raise
    except Exception as e:  # a reader thread's failure: the decisions so far stand, say what broke
        fail(f"input stream failed: {type(e).__name__}: {e}", 3)
    g = sess.gps_stats
    if g.skipped:
        sys.stderr.write(f"kerb: warning: --gps {gps}: {g.skipped} line(s) skipped (first: {g.first_problem})\n")
    if sess.obd is not None and sess.obd.bad:
        sys.stderr.write(f"kerb: warning: --obd {obd}: {sess.obd.bad} row(s) skipped (first: {sess.obd.first_problem})\n")
    if stats.fixes == 0:
        fail(f"--gps {gps}: no usable fix ({g.format or 'empty stream'}"
             f"{'; ' + g.first_problem if g.first_problem else ''})")
    if sess.runtime.policy is None:
        fail(f"{file}: {sess.runtime.error} (every decision was hybrid)")
