"""Drive-history simulator on the embedded Helsinki network: files, determinism, EV exhaust,
truth vs network tables, and the round trip through `kerb ingest`."""

from __future__ import annotations

import hashlib
import json
import shutil
import xml.etree.ElementTree as ET
from pathlib import Path

import duckdb
import numpy as np
import pandas as pd
import pytest

from pipeline.simulate.truth import compare_quarantine

#: Runs SUMO (a simulated drive history): with the slow tests, KERB_SLOW=1.
pytestmark = pytest.mark.slow

ARGS = ["--vehicle", "hel1", "--trips", "4", "--days", "2", "--seed", "3", "--persons-per-day", "120"]


def _tree_digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def sim(helsinki_network, tmp_path_factory, kerb):
    """One small simulated history (4 trips, pedestrians) on the session's Helsinki network."""
    out = tmp_path_factory.mktemp("sim") / "out"
    cp = kerb("--json", "simulate", "drives", "--out", str(out), *ARGS, db=helsinki_network, check=True)
    return out, json.loads(cp.stdout)


def test_files_are_written(sim):
    out, res = sim
    assert res["trips"] == 4
    gps = sorted((out / "gps").glob("hel1_*.csv"))
    can = sorted((out / "can").glob("hel1_*.log"))
    assert gps and can and len(gps) == res["gps_files"]
    head = gps[0].read_text().splitlines()[:2]
    assert head[0] == "vehicle_id,t,lat,lon,speed_kmh"
    assert head[1].startswith("hel1,2026-01-0") and head[1].split(",")[1].endswith("Z")
    n_fix = sum(len(p.read_text().splitlines()) - 1 for p in gps)
    assert n_fix == res["gps_fixes"] > 100
    line = can[0].read_text().splitlines()[0]
    assert line.startswith("(") and " can0 " in line and "#" in line
    for name in ("segments", "trips", "routes", "gps_artefacts", "steps"):
        assert (out / "truth" / f"{name}.parquet").exists()
    assert (out / "kerb_phev.dbc").exists() and (out / "kerb_phev_signals.toml").exists()
    # pedestrians: SUMO edgeData without the dated header, and the plain CSV
    text = (out / "pedestrians" / "edgedata.xml").read_text()
    assert "generated on" not in text
    root = ET.fromstring(text)
    assert root.tag == "meandata" and root.find("interval") is not None
    dens = pd.read_csv(out / "pedestrians" / "density.csv")
    assert list(dens.columns) == ["sumo_edge_id", "hour", "persons"]
    assert dens["persons"].sum() > 0 and dens["hour"].between(0, 23).all()


def test_same_seed_same_bytes(sim, helsinki_network, tmp_path, kerb):
    out, _ = sim
    again = tmp_path / "again"
    kerb("simulate", "drives", "--out", str(again), *ARGS, db=helsinki_network, check=True)
    a, b = _tree_digest(out), _tree_digest(again)
    assert a.keys() == b.keys()
    assert a == b


def test_ev_segments_have_zero_exhaust_and_both_modes_occur(sim):
    out, res = sim
    segs = pd.read_parquet(out / "truth" / "segments.parquet")
    steps = pd.read_parquet(out / "truth" / "steps.parquet")
    ev = segs[segs["mode"] == "ev"]
    ice = segs[segs["mode"] == "ice"]
    assert len(ev) > 0 and len(ice) > 0
    # exhaust exactly zero on every EV traversal, including the boundary steps
    assert (ev["co2_mg"].fillna(0) == 0).all() and (ev["nox_mg"].fillna(0) == 0).all()
    assert (ev["fuel_mg"].fillna(0) == 0).all()
    assert ice["co2_mg"].sum() > 0
    assert res["co2_mg_on_ev_segments"] == 0 and res["nox_mg_on_ev_segments"] == 0
    # every step booked to an EV segment ran with the electric class
    mode = dict(zip(zip(segs["trip_id"], segs["segment_id"]), segs["mode"]))
    on_ev = [mode.get((t, s)) == "ev" for t, s in zip(steps["trip_id"], steps["segment_id"])]
    assert steps.loc[on_ev, "ev"].all()
    # battery SOC follows SUMO electricity
    trips = pd.read_parquet(out / "truth" / "trips.parquet")
    assert ((trips["soc_end"] > 0) & (trips["soc_end"] <= 1)).all()
    assert np.isclose(segs["elec_kwh"].sum(), steps["elec_wh"].sum() / 1000)


def test_truth_consistent_with_network(sim, helsinki_network):
    out, _ = sim
    segs = pd.read_parquet(out / "truth" / "segments.parquet")
    con = duckdb.connect(str(helsinki_network), read_only=True)
    try:
        known = {r[0] for r in con.execute("SELECT segment_id FROM segments").fetchall()}
        succ = set(con.execute("SELECT segment_id, next_segment_id FROM segment_successors").fetchall())
    finally:
        con.close()
    ids = segs["segment_id"].dropna()
    assert ids.isin(known).all()
    assert segs["segment_id"].isna().mean() < 0.02
    pairs = ok = 0
    for _, g in segs.groupby("trip_id"):
        g = g.sort_values("seq")
        assert (g["t_enter"].to_numpy()[1:] == g["t_exit"].to_numpy()[:-1]).all()  # tiling
        assert (g["t_exit"] >= g["t_enter"]).all()
        s = g["segment_id"].tolist()
        for a, b in zip(s, s[1:]):
            if isinstance(a, str) and isinstance(b, str):
                pairs += 1
                ok += (a, b) in succ
    # the rest are U-turns SUMO drives where the segment graph has none (tests/test_match_truth.py)
    assert pairs > 50 and ok / pairs >= 0.98
    routes = pd.read_parquet(out / "truth" / "routes.parquet")
    assert len(routes) == 4 and np.isclose(routes["frequency"].sum(), 1.0)
    assert routes["frequency"].tolist() == pytest.approx([0.4, 0.3, 0.2, 0.1])
    first = {r[0] for r in routes["edges"]}
    assert len(first) == 1  # all habitual routes leave from home


def test_ingest_quarantines_exactly_the_injected_artefacts(sim, helsinki_network_copy, kerb):
    out, _ = sim
    db = helsinki_network_copy
    gps = sorted(str(p) for p in (out / "gps").glob("*.csv"))
    can = sorted(str(p) for p in (out / "can").glob("*.log"))
    g = json.loads(kerb("--json", "ingest", "gps", *gps, "--vehicle", "hel1", db=db, check=True).stdout)
    c = json.loads(kerb("--json", "ingest", "can", *can, "--vehicle", "hel1", "--dbc", str(out / "kerb_phev.dbc"),
                            "--signals", str(out / "kerb_phev_signals.toml"), db=db, check=True).stdout)
    art = pd.read_parquet(out / "truth" / "gps_artefacts.parquet")
    want = art[art["expect_quarantine"]]
    assert g["rows_bad"] == len(want)
    assert c["rows_bad"] == 0 and c["frames_unknown"] == 0 and c["frames_decoded"] == c["frames_read"] > 0
    con = duckdb.connect(str(db), read_only=True)
    try:
        q = con.execute("SELECT source_path, row_number, reason FROM quarantine").df()
        power = con.execute("SELECT sum(hv_power_kw) / 3600 FROM can_signals WHERE vehicle_id = 'hel1'").fetchone()[0]
    finally:
        con.close()
    cmp = compare_quarantine(out, q.itertuples(index=False))
    assert cmp["expected"] == len(want) > 0
    assert cmp["exact"], (cmp["unexpected"], cmp["missed"])
    assert cmp["reasons_ok"]
    # CAN pack power integrates to SUMO's electricity (1 Hz grid of the ingest)
    segs = pd.read_parquet(out / "truth" / "segments.parquet")
    assert power == pytest.approx(segs["elec_kwh"].sum(), rel=0.02)


def test_bad_input_is_one_line(helsinki_network, tmp_path, kerb):
    cp = kerb("simulate", "drives", "--vehicle", "a,b", "--out", str(tmp_path / "x"), db=helsinki_network)
    assert cp.returncode == 2 and cp.stderr.startswith("kerb: error: --vehicle") and "Traceback" not in cp.stderr
    cp = kerb("simulate", "drives", "--vehicle", "v", "--out", str(tmp_path / "x"), "--sampling-s", "0",
                  db=helsinki_network)
    assert cp.returncode == 2 and "--sampling-s" in cp.stderr
    cp = kerb("simulate", "drives", "--vehicle", "v", "--out", str(tmp_path / "x"), db=tmp_path / "empty.duckdb")
    assert cp.returncode == 2 and "network" in cp.stderr and "Traceback" not in cp.stderr


def test_home_near_without_an_edge_there_is_one_line(helsinki_network, tmp_path, kerb):
    # (0, 0) is in the Gulf of Guinea: no edge of the Helsinki net within 300 m (edge positions
    # come from the SUMO net's own geo-projection)
    cp = kerb("simulate", "drives", "--vehicle", "v", "--out", str(tmp_path / "x"), "--home-near", "0,0",
                  "--home-radius-m", "300", db=helsinki_network)
    assert cp.returncode == 2 and "Traceback" not in cp.stderr, cp.stderr
    line = cp.stderr.strip().splitlines()[-1]
    assert line.startswith("kerb: error: --home-near") and "no drivable edge within 300 m" in line
    nearest_km = float(line.split("the nearest is ")[1].split(" m")[0]) / 1000
    assert 6800 < nearest_km < 7200  # Helsinki is ~7,000 km from (0, 0): the geo-conversion is real
    cp = kerb("simulate", "drives", "--vehicle", "v", "--out", str(tmp_path / "x"), "--home-near", "60.2",
                  db=helsinki_network)
    assert cp.returncode == 2 and "--home-near '60.2': expected 2 numbers" in cp.stderr
