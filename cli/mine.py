"""CLI commands of the mine stage (thin layer over pipeline.mine): mine, predict (ingest density: cli.ingest)."""

from __future__ import annotations

from pathlib import Path

import typer

from cli.apps import app
from cli.common import db_path, emit


@app.command("mine")
def mine_cmd(
    vehicle: str = typer.Option(None, "--vehicle", help="Only this vehicle (default: every vehicle with matched trips)."),
    capacity: int = typer.Option(100, "--capacity", help="Routes kept per vehicle; a new route replaces the rarest."),
    order: int = typer.Option(1, "--order", help="Markov order k (next segment depends on the last k)."),
    min_fraction: float = typer.Option(0.5, "--min-fraction", help="Trim end segments covered less than this."),
    flow_edgedata: Path = typer.Option(None, "--flow-edgedata", help="SUMO edgeData XML of vehicle counts for f_s."),
    evaluate: bool = typer.Option(False, "--evaluate", help="Also score both route models on the newest 25 % of trips."),
    workers: int = typer.Option(1, "--workers", min=1, help="Dask worker processes (vehicles are mined in parallel); 1 = serial."),
    scheduler: str = typer.Option(None, "--scheduler", help="Address of an existing Dask scheduler (tcp://host:8786)."),
) -> None:
    """Routes, Markov transitions, segment energy stats and flows from the matched trips."""
    from pipeline.db import connect
    from pipeline.mine.stage import mine

    con = connect(db_path())
    res = mine(con, vehicle=vehicle, capacity=capacity, order=order, min_fraction=min_fraction,
               flow_edgedata=flow_edgedata, workers=workers, scheduler=scheduler)
    if evaluate:
        from pipeline.mine.evaluate import evaluate_vehicle
        from pipeline.mine.stage import vehicles_with_trips

        res["evaluation"] = {v: evaluate_vehicle(con, v, capacity=capacity, order=order)
                             for v in ([vehicle] if vehicle else vehicles_with_trips(con))}

    def human(r):
        print(f"{r['vehicles']} vehicles, {r['trips']} trips -> {r['routes']} routes "
              f"({r['routes_evicted']} evicted), {r['transitions']} transitions")
        print(f"storage: route store {r['routes_bytes']} B, Markov model {r['markov_bytes']} B")
        for v, e in r["energy"].items():
            print(f"  {v}: {e['electric_traversals']}/{e['traversals']} traversals electric; "
                  f"{e['segments_observed']} segments observed, {e['segments_model']} modelled")
        print(f"flows: {r['flow_rows']} rows on {r['flow_segments']} segments")
        for v, ev in r.get("evaluation", {}).items():
            last = ev["rows"][-1]
            print(f"  {v}: held-out {ev['test_trips']} trips after {last['trips_seen']} seen: next-segment top-1 "
                  f"routes {last['top1_routes']:.3f} / markov {last['top1_markov']:.3f}, "
                  f"Brier {last['brier_routes']:.4f} / {last['brier_markov']:.4f}")

    emit(res, human)


@app.command("predict")
def predict_cmd(
    vehicle: str = typer.Option(..., "--vehicle", help="Vehicle id."),
    segment: str = typer.Option(..., "--segment", help="The segment the car is on (r_i)."),
    prefix: str = typer.Option(None, "--prefix", help="Segments driven so far this trip, comma-separated."),
    model: str = typer.Option("routes", "--model", help="routes (the paper's route store) or markov."),
    top: int = typer.Option(20, "--top", help="Rows shown in the human output (JSON has all)."),
) -> None:
    """p_s for every segment reachable from SEGMENT, from the mined model."""
    from pipeline.db import connect
    from pipeline.mine.predict import predict

    con = connect(db_path(), read_only=True)
    pre = [s.strip() for s in prefix.split(",") if s.strip()] if prefix else None
    res = predict(con, vehicle, segment, prefix=pre, model=model)
    if not res["probabilities"]:  # like `kerb schedule show`: an unknown segment is an error, not an empty answer
        from pipeline.errors import KerbError

        raise KerbError(res["message"])

    def human(r):
        print(f"vehicle {r['vehicle']} on {r['segment']} ({r['model']} model): {r['message']}")
        for s, p in list(r["probabilities"].items())[:top]:
            print(f"  {p:8.4f}  {s}")
        if len(r["probabilities"]) > top:
            print(f"  ... {len(r['probabilities']) - top} more (--json for all)")

    emit(res, human)
