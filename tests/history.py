"""Planner's tables from a simulated history's truth, for tests and benches that need a planned
vehicle without map matching (``tests/car_fixtures.py``, ``tests/test_validate.py``,
``tests/test_car_replay.py``, ``python -m bench car``). Plain functions: each call takes its own
connection or database and folder.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.db import connect, insert_frame
from pipeline.mine.stage import mine

#: The trip budget (kWh) the validation and car replay tests plan and replay with.
BUDGET = 0.22

_MS_COLUMNS = ["vehicle_id", "trip_id", "seq", "segment_id", "t_enter", "t_exit"]


def _matched(con, vehicle: str, truth: pd.DataFrame) -> None:
    """The truth's segment sequences as ``matched_segments``."""
    ms = truth[["trip_id", "seq", "segment_id", "t_enter", "t_exit"]].assign(vehicle_id=vehicle)
    insert_frame(con, "matched_segments", ms, _MS_COLUMNS, ", ".join(_MS_COLUMNS))


def _energy_rows(con, truth: pd.DataFrame) -> list[tuple[str, int, float, float]]:
    """``(segment, n, mean kWh, max kWh)`` of the truth's EV energies; a length-based estimate where
    a segment was never driven electric (as the mining model does)."""
    lengths = dict(con.execute("SELECT segment_id, length_m FROM segments").fetchall())
    ev = truth.dropna(subset=["ev_kwh"]).groupby("segment_id")["ev_kwh"].agg(["size", "mean", "max"])
    rows = [(s, int(r["size"]), float(r["mean"]), float(r["max"])) for s, r in ev.iterrows()]
    per_m = float(np.median([m / max(lengths[s], 1.0) for s, _, m, _ in rows]))
    for s in set(truth["segment_id"]) - set(ev.index):
        rows.append((s, 0, per_m * lengths[s], 1.3 * per_m * lengths[s]))
    return rows


def _densities(con, segments, seed: int, source: str) -> None:
    """Lognormal hourly pedestrian densities on ``segments``."""
    rng = np.random.default_rng(seed)
    con.executemany(f"INSERT INTO pedestrian_density VALUES (?, ?, ?, '{source}')",
                    [(s, h, float(rng.lognormal(4.0, 1.0))) for s in segments for h in range(24)])


def plan_from_truth(con, vehicle: str, train: pd.DataFrame, segments: list[str], seed: int) -> None:
    """The planner's tables from a simulated history's truth: its segment sequences as matched
    trips, mined routes and transitions, the truth's EV energies as ``segment_energy`` and
    lognormal pedestrian densities on ``segments``."""
    _matched(con, vehicle, train)
    mine(con, vehicle)
    rows = _energy_rows(con, train)
    con.execute("DELETE FROM segment_energy WHERE vehicle_id = ?", [vehicle])
    con.executemany("INSERT INTO segment_energy VALUES (?, ?, ?, ?, ?, NULL, NULL, 'bench')",
                    [(vehicle, *r) for r in rows])
    _densities(con, segments, seed, "bench")


def simulated_history(db: Path, tmp: Path) -> None:
    """Simulate 10 trips of vehicle ``hel1`` on the network in ``db`` (SUMO, output under ``tmp``);
    write matched_segments, segment_energy and densities from the truth (not mined: the
    validation stage mines its training trips itself)."""
    from pipeline.simulate.stage import DriveConfig, simulate_from_db

    con = connect(db)
    try:
        cfg = DriveConfig(vehicle_id="hel1", out_dir=tmp / "sim", routes=2, trips=10, days=4, seed=3,
                          pedestrians=False, artefacts=False, route_length_m=(800.0, 2000.0))
        simulate_from_db(con, cfg)
        truth = pd.read_parquet(tmp / "sim" / "truth" / "segments.parquet")
        _matched(con, "hel1", truth)
        con.executemany("INSERT INTO segment_energy VALUES ('hel1', ?, ?, ?, ?, NULL, NULL, 'test')",
                        _energy_rows(con, truth))
        _densities(con, sorted(set(truth["segment_id"])), 0, "test")
    finally:
        con.close()
