"""A small simulated history on the real Helsinki network, planned and exported, for the car tests.

The simulator drives a driver's habitual routes in SUMO and writes what a car would log (GPS CSV,
candump with kerb's DBC) plus the truth; the truth's segment sequences stand in for matched trips
(as in the validation tests), the truth's EV energies for the mined ones; then the ordinary
mine -> plan -> export chain writes the file the car loads.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pandas as pd

VEHICLE = "car1"
BUDGET = 0.22


def build_export(network_db: Path, tmp: Path, trips: int = 6, seed: int = 5) -> dict:
    """Simulate, plan and export; returns paths (db, export, sim folder) and the truth frames."""
    from pipeline.db import connect
    from pipeline.export import export_vehicle
    from pipeline.keys import init_keys
    from pipeline.mine.stage import mine
    from pipeline.plan.stage import plan
    from pipeline.simulate.run import DriveConfig, simulate_from_db

    db = tmp / "kerb.duckdb"
    shutil.copyfile(network_db, db)
    con = connect(db)
    try:
        cfg = DriveConfig(vehicle_id=VEHICLE, out_dir=tmp / "sim", routes=2, trips=trips, days=3, seed=seed,
                          pedestrians=False, artefacts=False, route_length_m=(800.0, 2000.0))
        simulate_from_db(con, cfg)
        truth = pd.read_parquet(tmp / "sim" / "truth" / "segments.parquet").dropna(subset=["segment_id"])
        truth["seq"] = truth.groupby("trip_id").cumcount()
        ms = truth[["trip_id", "seq", "segment_id", "t_enter", "t_exit"]].assign(vehicle_id=VEHICLE)
        con.register("_ms", ms)
        con.execute("INSERT INTO matched_segments (vehicle_id, trip_id, seq, segment_id, t_enter, t_exit) "
                    "SELECT vehicle_id, trip_id, seq, segment_id, t_enter, t_exit FROM _ms")
        con.unregister("_ms")
        mine(con, VEHICLE)
        lengths = dict(con.execute("SELECT segment_id, length_m FROM segments").fetchall())
        ev = truth.dropna(subset=["ev_kwh"]).groupby("segment_id")["ev_kwh"].agg(["size", "mean", "max"])
        rows = [(s, int(r["size"]), float(r["mean"]), float(r["max"])) for s, r in ev.iterrows()]
        per_m = float(np.median([m / max(lengths[s], 1.0) for s, _, m, _ in rows]))
        for s in set(truth["segment_id"]) - set(ev.index):
            rows.append((s, 0, per_m * lengths[s], 1.3 * per_m * lengths[s]))
        con.execute("DELETE FROM segment_energy WHERE vehicle_id = ?", [VEHICLE])
        con.executemany(f"INSERT INTO segment_energy VALUES ('{VEHICLE}', ?, ?, ?, ?, NULL, NULL, 'test')", rows)
        rng = np.random.default_rng(0)
        segs = sorted(set(truth["segment_id"]))
        con.executemany("INSERT INTO pedestrian_density VALUES (?, ?, ?, 'test')",
                        [(s, h, float(rng.lognormal(4.0, 1.0))) for s in segs for h in range(24)])
        plan(con, VEHICLE, "expected")
        keys = init_keys(tmp / "keys")
        out = export_vehicle(con, VEHICLE, tmp / f"{VEHICLE}.kerb", key=keys["private_key"])
    finally:
        con.close()
    return {"db": db, "export": Path(out["path"]), "export_info": out, "public_key": Path(keys["public_key"]), "sim": tmp / "sim", "truth": truth,
            "trips": pd.read_parquet(tmp / "sim" / "truth" / "trips.parquet")}
