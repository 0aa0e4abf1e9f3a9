"""Petrol-mode exhaust per segment (``segment_exhaust``) mined from a small simulated history on
the real Helsinki network: CAN logs through ``kerb ingest can``, the simulator's true traversals
standing in for matched trips, NOx from SUMO's HBEFA4 model on the CAN speed, checked against
the simulator's own per-traversal NOx and fuel."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from tests.support import run_kerb

#: Runs SUMO (a simulated drive history): with the slow tests, KERB_SLOW=1.
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def mined(helsinki_network, tmp_path_factory):
    import shutil

    from pipeline.db import connect
    from pipeline.simulate.stage import DriveConfig, simulate_from_db

    tmp = tmp_path_factory.mktemp("exhaust")
    db = tmp / "kerb.duckdb"
    shutil.copyfile(helsinki_network, db)
    con = connect(db)
    try:
        cfg = DriveConfig(vehicle_id="ex1", out_dir=tmp / "sim", routes=2, trips=6, days=2, seed=5,
                          pedestrians=False, artefacts=False, ev_trip_share=0.0, battery_kwh=0.3,
                          route_length_m=(800.0, 2000.0))
        simulate_from_db(con, cfg)
    finally:
        con.close()
    sim = tmp / "sim"
    run_kerb("ingest", "can", *sorted(str(p) for p in (sim / "can").glob("*.log")), "--vehicle", "ex1",
             "--dbc", str(sim / "kerb_phev.dbc"), "--signals", str(sim / "kerb_phev_signals.toml"), db=db, check=True)
    truth = pd.read_parquet(sim / "truth" / "segments.parquet").dropna(subset=["segment_id"])
    con = connect(db)
    try:
        ms = truth[["trip_id", "seq", "segment_id", "t_enter", "t_exit", "fraction"]].assign(vehicle_id="ex1")
        con.register("_ms", ms)
        con.execute("INSERT INTO matched_segments (vehicle_id, trip_id, seq, segment_id, t_enter, t_exit, fraction) "
                    "SELECT vehicle_id, trip_id, seq, segment_id, t_enter, t_exit, fraction FROM _ms")
        from pipeline.db import stage_run
        from pipeline.mine.exhaust import segment_exhaust

        with stage_run(con, "mine.exhaust", {}) as rec:
            facts = segment_exhaust(con, "ex1")
            rec.rows_out = facts["segments_observed"] + facts["segments_model"]
        with stage_run(con, "mine.exhaust", {}) as rec:  # rerunnable: same rows
            again = segment_exhaust(con, "ex1")
        table = con.execute("SELECT * FROM segment_exhaust ORDER BY segment_id").df()
    finally:
        con.close()
    return truth, facts, again, table


def test_exhaust_matches_the_simulator(mined):
    truth, facts, again, table = mined
    assert facts == again and facts["petrol_traversals"] > 20
    assert facts["fuel_from_can"] == facts["petrol_traversals"]  # the simulated car reports its fuel rate
    obs = table[table["source"] == "observed"].set_index("segment_id")
    assert (obs["n"] > 0).all() and (obs["nox_source"] == "model:hbefa4").all()
    pt = truth[(truth["ev_steps"] == 0) & (truth["fraction"] >= 0.9)]
    t_nox = pt.groupby("segment_id")["nox_mg"].mean().reindex(obs.index)
    t_fuel = (pt.groupby("segment_id")["fuel_mg"].mean() / 745.0).reindex(obs.index)
    ok = t_nox.notna()
    assert ok.sum() >= 8
    # The same HBEFA4 class on the CAN speed: NOx per segment within a few per cent of the
    # simulator's in total, and segment by segment closely correlated.
    assert obs.loc[ok, "nox_mg"].sum() / t_nox[ok].sum() == pytest.approx(1.0, abs=0.15)
    assert np.corrcoef(obs.loc[ok, "nox_mg"], t_nox[ok])[0, 1] > 0.85
    assert obs.loc[ok, "fuel_ml"].sum() / t_fuel[ok].sum() == pytest.approx(1.0, abs=0.2)


def test_segments_never_on_petrol_get_a_length_estimate(mined):
    truth, _, _, table = mined
    mod = table[table["source"] == "model"]
    # every driven segment has a row: observed on petrol, or estimated from its length
    assert set(table["segment_id"]) == set(truth["segment_id"])
    assert len(mod) > 0
    assert (mod["n"] == 0).all() and (mod["nox_mg"] > 0).all()
