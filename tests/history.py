"""The planner's tables from a simulated history's truth, for tests and benches that need a
planned vehicle without map matching (``tests/car_fixtures.py``, ``python -m bench car``)."""

from __future__ import annotations

import numpy as np
import pandas as pd

from pipeline.db import insert_frame
from pipeline.mine.stage import mine


def plan_from_truth(con, vehicle: str, train: pd.DataFrame, segments: list[str], seed: int) -> None:
    """The planner's tables from a simulated history's truth: its segment sequences as matched
    trips, mined routes and transitions, the truth's EV energies as ``segment_energy`` (a
    length-based estimate where a segment was never driven electric, as the mining model does)
    and lognormal pedestrian densities on ``segments``."""
    ms = train[["trip_id", "seq", "segment_id", "t_enter", "t_exit"]].assign(vehicle_id=vehicle)
    insert_frame(con, "matched_segments", ms, ["vehicle_id", "trip_id", "seq", "segment_id", "t_enter", "t_exit"],
                 "vehicle_id, trip_id, seq, segment_id, t_enter, t_exit")
    mine(con, vehicle)
    lengths = dict(con.execute("SELECT segment_id, length_m FROM segments").fetchall())
    ev = train.dropna(subset=["ev_kwh"]).groupby("segment_id")["ev_kwh"].agg(["size", "mean", "max"])
    rows = [(s, int(r["size"]), float(r["mean"]), float(r["max"])) for s, r in ev.iterrows()]
    per_m = float(np.median([m / max(lengths[s], 1.0) for s, _, m, _ in rows]))
    for s in set(train["segment_id"]) - set(ev.index):
        rows.append((s, 0, per_m * lengths[s], 1.3 * per_m * lengths[s]))
    con.execute("DELETE FROM segment_energy WHERE vehicle_id = ?", [vehicle])
    con.executemany("INSERT INTO segment_energy VALUES (?, ?, ?, ?, ?, NULL, NULL, 'bench')",
                    [(vehicle, *r) for r in rows])
    rng = np.random.default_rng(seed)
    con.executemany("INSERT INTO pedestrian_density VALUES (?, ?, ?, 'bench')",
                    [(s, h, float(rng.lognormal(4.0, 1.0))) for s in segments for h in range(24)])
