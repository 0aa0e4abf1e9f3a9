"""CLI commands of the validate stage (thin layer over pipeline.validate)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from cli.apps import app
from cli.common import db_path, emit


def _human(r: dict) -> None:
    rp = r["replay"]
    print(f"validated {r['vehicle']}: {r['held_out_trips']} held-out trips x {len(r['strategies'])} strategies "
          f"({r['runs']} runs, {r['runs_failed']} failed), budget {r['budget_kwh']:g} kWh")
    print(f"replay: {rp['simulated_s']:.0f} simulated s, {rp['sim_s_per_wall_s']} simulated s per wall s")
    red = {x["strategy"]: x for x in r["reduction_vs_none_opt"]}
    redd = {x["strategy"]: x for x in r["reduction_vs_depleting"]}
    print(f"{'strategy':<12} {'EV kWh':>8} {'overruns':>8} {'vs None-Opt':>22} {'vs depleting':>22}")

    def pct(x):
        return "-" if not x or x["median"] is None else f"{100 * x['median']:6.1f}% [{100 * x['q25']:.0f},{100 * x['q75']:.0f}]"

    for t in r["table"]:
        s = t["strategy"]
        print(f"{s:<12} {t['energy_used_kwh']:8.4f} {t['overruns']:8d} {pct(red.get(s)):>22} {pct(redd.get(s)):>22}")
    cuts = {k: n for k, n in r.get("guard_cuts", {}).items() if n}
    if cuts:
        print("budget guard tripped: " + ", ".join(
            f"{k} {n} trip(s), EV metres lost on {r['guard_cuts_with_ev_lost'].get(k, 0)} ({r['guard_cut_ev_m'].get(k, 0):.0f} m)"
            for k, n in cuts.items()))
    share = {x["strategy"]: x for x in r.get("hindsight_share_vs_none_opt", [])}
    if share:
        print("share of the hindsight bound's reduction captured (vs None-Opt, median [IQR]): " + ", ".join(
            f"{k} {pct(v)}" for k, v in share.items()))
    for k, v in r["checks"].items():
        print(f"  {k}: {'holds' if v['holds'] else 'does not hold'}")
    if r.get("recorded_streams"):
        rs = r["recorded_streams"]
        print(f"recorded the car's streams of {rs['trips']} shipped run(s): {rs['dir']}")
    if r.get("report"):
        print(f"report: {r['report']}")


@app.command("validate")
def validate_cmd(
    vehicle: Optional[str] = typer.Option(None, "--vehicle", help="Vehicle (default: the only one with matched trips)."),
    trips: int = typer.Option(50, "--trips", help="Held-out trips replayed (the newest; at most half of them)."),
    report: Optional[Path] = typer.Option(None, "--report", help="Write report.html and the PNG figures here."),
    budget_kwh: float = typer.Option(0.22, "--budget-kwh", help="EV budget per trip (5 % of 4.4 kWh)."),
    seed: int = typer.Option(0, "--seed", help="SUMO / walker seed."),
    strategies: Optional[str] = typer.Option(None, "--strategies", help="Comma-separated subset (default all)."),
    walker_cap: int = typer.Option(150, "--walker-cap", help="Most walkers added per run."),
    guard: bool = typer.Option(False, "--guard/--no-guard", help="Budget guard for every strategy: petrol once the budget is spent, whatever the plan."),
    robust_net: bool = typer.Option(True, "--robust-net/--no-robust-net", help="The budget guard for Robust and the shipped policy (the car runtime's own guard), as a safety net under their reserves (reported when it acts)."),
    weight: Optional[str] = typer.Option(None, "--weight", help="The shipped policy's weight w_s: exhaust (d_s x petrol NOx, segment_exhaust; the export's default) or ev_energy (d_s x EV energy, the paper's)."),
    record_streams: Optional[Path] = typer.Option(None, "--record-streams", help="Write the car's streams of every held-out shipped run here (1 Hz NMEA, the battery's energy feed, the replay's decisions) with the signed export it loaded, for kerb vehicle run."),
    rerender: bool = typer.Option(False, "--rerender", help="Only write the report again from the stored tables (needs --report)."),
) -> None:
    """SUMO replay of held-out trips with pedestrians and per-segment re-planning; strategies compared."""
    from pipeline.db import connect
    from pipeline.validate.stage import validate

    names = [s.strip() for s in strategies.split(",") if s.strip()] if strategies else None
    con = connect(db_path())
    try:
        if rerender:
            from pipeline.errors import KerbError
            from pipeline.validate.stage import rerender_report

            if report is None:
                raise KerbError("--rerender needs --report DIR")
            res = rerender_report(con, report, vehicle)
            emit(res, _human)
            return
        res = validate(con, vehicle=vehicle, trips=trips, report_dir=report, budget_kwh=budget_kwh, seed=seed,
                       strategies=names, walker_cap=walker_cap, guard=guard, robust_net=robust_net, weight=weight,
                       record_streams=record_streams)
    finally:
        con.close()
    emit(res, _human)
