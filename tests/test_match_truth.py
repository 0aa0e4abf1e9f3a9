"""The simulator's ground truth as a map-matching reference: a connected segment path that follows
the car, with the driven and the GPS-observed share of each segment, and ``kerb match-eval`` on it.

The sim runs on the session's real Helsinki network (20 trips, half of them one-off routes).
Before the junction fixes of segment_sumo and the truth, 2.6 % of its consecutive truth pairs
were not in segment_successors (not counting U-turns); now none is.
"""

from __future__ import annotations

import json

import duckdb
import numpy as np
import pandas as pd
import pytest
import shapely
from shapely.geometry import LineString

from pipeline.simulate.truth import segment_runs

#: Runs SUMO (a simulated drive history): with the slow tests, KERB_SLOW=1.
pytestmark = pytest.mark.slow

ARGS = ["--vehicle", "hel2", "--trips", "20", "--days", "4", "--seed", "2", "--one-off-share", "0.5",
        "--no-pedestrians"]


@pytest.fixture(scope="module")
def sim(helsinki_network, tmp_path_factory, kerb):
    out = tmp_path_factory.mktemp("truth") / "out"
    kerb("simulate", "drives", "--out", str(out), *ARGS, db=helsinki_network, check=True)
    return out


@pytest.fixture(scope="module")
def net(helsinki_network):
    con = duckdb.connect(str(helsinki_network), read_only=True)
    try:
        succ = set(con.execute("SELECT segment_id, next_segment_id FROM segment_successors").fetchall())
        seg = con.execute("SELECT segment_id, reverse_segment_id, length_m, geometry FROM segments").df()
    finally:
        con.close()
    return succ, seg


def test_truth_is_a_connected_segment_path(sim, net):
    succ, seg = net
    rev = dict(zip(seg["segment_id"], seg["reverse_segment_id"]))
    truth = pd.read_parquet(sim / "truth" / "segments.parquet")
    pairs = uturns = 0
    broken = []
    for tid, g in truth.sort_values(["trip_id", "seq"]).groupby("trip_id"):
        ids = [s for s in g["segment_id"] if isinstance(s, str)]
        for a, b in zip(ids, ids[1:]):
            pairs += 1
            if (a, b) in succ:
                continue
            if rev.get(a) == b:  # SUMO may turn a car round where the segment graph has no U-turn
                uturns += 1
            else:
                broken.append((tid, a, b))
    assert pairs > 400
    assert broken == []
    assert uturns <= 0.01 * pairs


def test_truth_follows_the_car(sim, net):
    """Every step on a SUMO edge is booked to a segment that runs alongside the car."""
    _, seg = net
    steps = pd.read_parquet(sim / "truth" / "steps.parquet")
    steps = steps[~steps["edge"].str.startswith(":") & steps["segment_id"].notna()]
    lat0 = float(steps["lat"].mean())
    kx, ky = 111_320.0 * np.cos(np.radians(lat0)), 110_540.0

    def xy(c):
        return np.column_stack([c[:, 0] * kx, c[:, 1] * ky])

    geom = {s: LineString(xy(shapely.get_coordinates(shapely.from_wkb(bytes(g)))))
            for s, g in zip(seg["segment_id"], seg["geometry"])}
    pts = shapely.points(xy(steps[["lon", "lat"]].to_numpy()))
    d = np.array([shapely.distance(p, geom[s]) for p, s in zip(pts, steps["segment_id"])])
    # SUMO draws each direction half a road width off the OSM centre line
    assert len(d) > 2000 and np.quantile(d, 0.99) < 8.0 and d.max() < 15.0


def test_truth_fractions(sim):
    truth = pd.read_parquet(sim / "truth" / "segments.parquet")
    assert truth["fraction"].between(0, 1).all() and truth["observed_fraction"].between(0, 1).all()
    assert (truth["observed_fraction"] <= truth["fraction"] + 1e-9).all()
    starts = ends = 0
    for _, g in truth.sort_values(["trip_id", "seq"]).groupby("trip_id"):
        f = g["fraction"].to_numpy()
        assert (f[1:-1] == 1.0).all()  # only where the car departs and arrives
        starts += f[0] < 1
        ends += f[-1] < 1
    assert starts >= 15 and ends >= 15


def test_match_eval_scores_the_observed_drive(sim, helsinki_network_copy, kerb):
    db = helsinki_network_copy
    kerb("ingest", "gps", *map(str, sorted((sim / "gps").glob("*.csv"))), "--vehicle", "hel2", db=db, check=True)
    kerb("match", db=db, check=True)
    cp = kerb("match-eval", "--truth", str(sim / "truth" / "segments.parquet"), "--vehicle", "hel2",
                  "--json", db=db, check=True)
    r = json.loads(cp.stdout)
    assert r["n_trips"] == 20 and r["truth"] == "observed_fraction"
    assert r["precision"] > 0.95 and r["recall"] > 0.95
    # the whole drive includes metres before the first and after the last fix
    assert r["whole_drive"]["recall"] <= r["recall"] + 1e-9


def _trip(lon, lat, segs, dt=1.0):
    n = len(lon)
    return pd.DataFrame({"trip_id": "x", "t": 1_767_600_000.0 + np.arange(1, n + 1) * dt, "lon": lon, "lat": lat,
                         "speed_ms": np.full(n, 10.0), "segment_id": segs, "elec_wh": 1.0, "co2_mg": 0.0,
                         "nox_mg": 0.0, "pmx_mg": 0.0, "fuel_mg": 0.0, "ev": True})


def test_put_back_connector_is_the_one_the_car_drove():
    # a (0..100 m east) then b (from 200 m east): two connectors join them, the direct one (x,
    # 100 m) and a detour north (y1, y2: 80 m + 110 m); the car drives the detour.
    m = 1 / 111_320.0
    line = {"a": [(0, 0), (100, 0)], "x": [(100, 0), (200, 0)], "y1": [(100, 0), (140, 60)],
            "y2": [(140, 60), (200, 0)], "b": [(200, 0), (300, 0)]}
    geometry = {s: LineString([(x * m, y * m) for x, y in c]) for s, c in line.items()}
    lengths = {s: g.length / m for s, g in geometry.items()}
    succ = {"a": {"x", "y1"}, "x": {"b"}, "y1": {"y2"}, "y2": {"b"}}
    path = [(10 * k, 0) for k in range(11)] + [(100 + 4 * k, 6 * k) for k in range(1, 11)] + \
        [(140 + 6 * k, 60 - 6 * k) for k in range(1, 11)] + [(200 + 10 * k, 0) for k in range(1, 6)]
    lon = np.array([p[0] * m for p in path])
    lat = np.array([p[1] * m for p in path])
    segs = ["a"] * 11 + ["a"] * 10 + ["b"] * 15  # SUMO had no lane for the connectors
    runs = segment_runs(_trip(lon, lat, segs), {}, 1.0, succ, lengths, geometry)
    assert runs["segment_id"].tolist() == ["a", "y1", "y2", "b"]
    assert runs["n_steps"].tolist() == [21, 0, 0, 15]
    # without geometry the shortest connector is the only guess
    assert segment_runs(_trip(lon, lat, segs), {}, 1.0, succ, lengths)["segment_id"].tolist() == ["a", "x", "b"]


def test_first_and_last_segment_shares():
    # one 100 m segment; the car drives from 20 m (its first step ends at 30 m) to 70 m
    m = 1 / 111_320.0
    geometry = {"s": LineString([(0, 0), (100 * m, 0)])}
    xs = np.arange(30, 71, 10.0)
    steps = _trip(xs * m, np.zeros(len(xs)), ["s"] * len(xs))
    t = steps["t"].to_numpy()
    runs = segment_runs(steps, {}, 1.0, {}, {"s": 100.0}, geometry, observed=(t[1], t[-2]))
    assert runs["fraction"].iloc[0] == pytest.approx(0.5, abs=0.01)  # 20 .. 70 m
    assert runs["observed_fraction"].iloc[0] == pytest.approx(0.2, abs=0.01)  # fixes at 40 .. 60 m


def test_segments_driven_before_leaving_the_network_are_put_back():
    # a, then c (a's successor, no SUMO lane of its own), then the car leaves the network onto a
    # road the segment graph lacks (steps without segment) and joins b far away.
    m = 1 / 111_320.0
    line = {"a": [(0, 0), (100, 0)], "c": [(100, 0), (140, 0)], "e": [(140, 0), (140, 100)],
            "b": [(300, 0), (400, 0)]}
    geometry = {s: LineString([(x * m, y * m) for x, y in c]) for s, c in line.items()}
    lengths = {s: g.length / m for s, g in geometry.items()}
    succ = {"a": {"c"}, "c": {"e"}}
    path = [(10 * k, 0) for k in range(11)] + [(100 + 10 * k, 0) for k in range(1, 21)] + \
        [(300 + 10 * k, 0) for k in range(1, 11)]
    lon = np.array([p[0] * m for p in path])
    lat = np.array([p[1] * m for p in path])
    segs = ["a"] * 11 + [None] * 20 + ["b"] * 10
    runs = segment_runs(_trip(lon, lat, segs), {}, 1.0, succ, lengths, geometry)
    ids = runs["segment_id"].tolist()
    assert ids[:2] == ["a", "c"] and pd.isna(ids[2]) and ids[3] == "b"  # e goes north: not driven
    assert (runs["t_enter"].to_numpy()[1:] == runs["t_exit"].to_numpy()[:-1]).all()
