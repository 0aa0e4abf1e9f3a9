"""A small simulated history on the real Helsinki network, planned and exported, for the car tests.

The simulator drives a driver's habitual routes in SUMO and writes what a car would log (GPS CSV,
candump with kerb's DBC) plus the truth; :func:`tests.history.plan_from_truth` turns the truth
into the planner's tables (as the validation tests do) and ``kerb export`` writes the signed file
the car loads (h-13a's trie policy). Also the OBD polled-log writer the car's OBD energy tests
share. Plain functions: each call takes its own folder and parameters.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pandas as pd

from tests.history import plan_from_truth

VEHICLE = "car1"


def build_export(network_db: Path, tmp: Path, trips: int = 6, seed: int = 5) -> dict:
    """Simulate, plan and export; returns paths (db, export, sim folder) and the truth frames."""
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


#: The two Prius Gen III rows the car needs, in the PID table's layout (kerb ingest obd's reader).
OBD_PIDS = ('"Name","ShortName","ModeAndPID","Equation","Min Value","Max Value","Units","Header"\n'
            '"VL-Voltage before Boosting","VLB","2174","(F * 256 + G) / 2","0","300","V","7E2"\n'
            '"Batt Pack Current Val","Bty Curr","2198","(A * 256 + B) / 100 - 327.68","-200","200","Amperes","7E2"\n'
            '"Engine Speed","RPM","010C","(A * 256 + B) / 4","0","16383.75","rpm","7E0"\n')


def obd_poll_lines(samples) -> list[str]:
    """A polled log (time,header,pid,data) from ``(t, current_a, voltage_v)``: the voltage asked
    0.2 s before each current, as a dongle cycling through its PIDs does."""
    from datetime import datetime, timezone

    def iso(t):
        return datetime.fromtimestamp(t, timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")

    out = ["time,header,pid,data"]
    for t, i, v in samples:
        raw_v, raw_i = round(v * 2), round((i + 327.68) * 100)
        out.append(f"{iso(t - 0.2)},7E2,2174,3C 3C 3C 3C 00 {raw_v >> 8:02X} {raw_v & 255:02X} 00")
        out.append(f"{iso(t)},7E2,2198,{raw_i >> 8:02X} {raw_i & 255:02X} 10 20")
    return out
