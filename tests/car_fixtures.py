"""A small simulated history on the real Helsinki network, planned and exported, for the car tests.

The simulator drives a driver's habitual routes in SUMO and writes what a car would log (GPS CSV,
candump with kerb's DBC) plus the truth; :func:`tests.history.plan_from_truth` turns the truth
into the planner's tables (as the validation tests do) and ``kerb export`` writes the signed file
the car loads (h-13a's trie policy).
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pandas as pd

VEHICLE = "car1"
BUDGET = 0.22


def build_export(network_db: Path, tmp: Path, trips: int = 6, seed: int = 5) -> dict:
    """Simulate, plan and export; returns paths (db, export, sim folder) and the truth frames."""
    from tests.history import plan_from_truth
    from pipeline.db import connect
    from pipeline.export.stage import export_vehicle
    from pipeline.keys import init_keys
    from pipeline.plan.stage import plan
    from pipeline.simulate.stage import DriveConfig, simulate_from_db

    db = tmp / "kerb.duckdb"
    shutil.copyfile(network_db, db)
    con = connect(db)
    try:
        cfg = DriveConfig(vehicle_id=VEHICLE, out_dir=tmp / "sim", routes=2, trips=trips, days=3, seed=seed,
                          pedestrians=False, artefacts=False, route_length_m=(800.0, 2000.0))
        simulate_from_db(con, cfg)
        truth = pd.read_parquet(tmp / "sim" / "truth" / "segments.parquet").dropna(subset=["segment_id"])
        truth["seq"] = truth.groupby("trip_id").cumcount()
        plan_from_truth(con, VEHICLE, truth, sorted(set(truth["segment_id"])), seed=0)
        plan(con, VEHICLE, "expected")
        keys = init_keys(tmp / "keys")
        out = export_vehicle(con, VEHICLE, tmp / f"{VEHICLE}.kerb", key=keys["private_key"])
    finally:
        con.close()
    return {"db": db, "export": Path(out["path"]), "export_info": out, "public_key": Path(keys["public_key"]),
            "sim": tmp / "sim", "truth": truth, "trips": pd.read_parquet(tmp / "sim" / "truth" / "trips.parquet")}
