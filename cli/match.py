"""CLI commands of the match stage (thin layer over pipeline.match)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from cli.apps import app
from cli.common import db_path, emit


def _show_match(r: dict) -> None:
    print(f"trips       {r['trips']}  (matched {r['matched']})")
    print("status      " + (", ".join(f"{k} {v}" for k, v in r["status"].items()) or "-"))
    print(f"segments    {r['segments']} rows written")
    pps = r["points_per_s"]
    print(f"fixes       {r['points']} in {r['wall_s']:.2f} s" + (f"  ({pps:,.0f} fixes/s)" if pps else ""))
    where = r["scheduler"] or f"{r['workers']} worker(s)"
    print(f"ran on      {where}")


@app.command("match")
def match(
    vehicle: Optional[str] = typer.Option(None, "--vehicle", help="Only this vehicle's trips."),
    workers: int = typer.Option(1, "--workers", help="Dask LocalCluster worker processes (1 = in-process)."),
    scheduler: Optional[str] = typer.Option(None, "--scheduler", help="Address of a running Dask scheduler."),
    sigma_m: Optional[float] = typer.Option(None, "--sigma-m", help="GPS sigma (m); default: estimated per trip."),
    beta_m: Optional[float] = typer.Option(None, "--beta-m", help="Transition beta (m); default: estimated per trip."),
    candidates: Optional[int] = typer.Option(None, "--candidates", help="Candidates kept per fix (default: MatchParams.k)."),
) -> None:
    """HMM map matching of all unmatched trips into matched_segments and match_quality."""
    from pipeline.constructs.match import MatchParams
    from pipeline.db import connect
    from pipeline.errors import KerbError
    from pipeline.match.stage import match_trips

    for name, v in (("--sigma-m", sigma_m), ("--beta-m", beta_m), ("--candidates", candidates)):
        if v is not None and not v > 0:
            raise KerbError(f"{name} {v}: must be > 0")
    con = connect(db_path())
    try:
        r = match_trips(con, vehicle=vehicle, workers=workers, scheduler=scheduler,
                        params=MatchParams(sigma_m=sigma_m, beta_m=beta_m,
                                           **({} if candidates is None else {"k": candidates})))
    finally:
        con.close()
    emit(r, _show_match)


def _show_eval(r: dict) -> None:
    if not r["n_trips"]:
        print("no trip of the truth file matched a trip in the database")
        return
    print(f"trips scored      {r['n_trips']}")
    print(f"precision         {r['precision']:.4f}  (median {r['median_precision']:.4f})")
    print(f"recall            {r['recall']:.4f}  (median {r['median_recall']:.4f})")
    if "recall_driven" in r:
        print(f"recall (driven m) {r['recall_driven']:.4f}  (truth's driven metres on matched segments)")
    print(f"route mismatch    {r['rmf']:.4f}  (median {r['median_rmf']:.4f})")


@app.command("match-eval")
def match_eval(
    truth: Path = typer.Option(..., "--truth", help="Ground-truth Parquet (trip_id, seq, segment_id, t_enter, "
                                                    "t_exit), e.g. the simulator's truth/segments.parquet."),
    vehicle: Optional[str] = typer.Option(None, "--vehicle", help="Vehicle of the truth (when it has no vehicle_id)."),
) -> None:
    """Score matched_segments against ground truth: length-based precision, recall and RMF."""
    from pipeline.db import connect
    from pipeline.match.evaluate import evaluate_db

    con = connect(db_path(), read_only=True)
    try:
        r = evaluate_db(con, truth, vehicle=vehicle)
    finally:
        con.close()
    emit(r if r.get("n_trips") else {**r, "trips": []}, _show_eval)
