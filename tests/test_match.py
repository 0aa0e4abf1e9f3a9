"""Map matching on the real Helsinki network: accuracy, times, robustness, Dask, CLI."""

from __future__ import annotations

import json

import duckdb
import networkx as nx
import numpy as np
import pandas as pd
import pytest

from pipeline.constructs.match import MatchParams
from pipeline.match.compact import MatchNetwork
from pipeline.match.evaluate import score_trip
from pipeline.match.matcher import HmmMatcher
from pipeline.match.synthetic import make_trace


@pytest.fixture(scope="module")
def net(helsinki_network) -> MatchNetwork:
    con = duckdb.connect(str(helsinki_network), read_only=True)
    try:
        return MatchNetwork.from_db(con)
    finally:
        con.close()


@pytest.fixture(scope="module")
def matcher(net) -> HmmMatcher:
    return HmmMatcher(net)


def _lengths(net):
    return dict(enumerate(net.length))


def _insert_trip(con, vehicle, trip, t, lon, lat):
    ts = pd.to_datetime(np.round(np.asarray(t) * 1e6).astype("int64"), unit="us", utc=True)
    con.register("_p", pd.DataFrame({"vehicle_id": vehicle, "trip_id": trip, "t": ts, "lat": lat, "lon": lon}))
    con.execute("INSERT INTO gps_points (vehicle_id, t, lat, lon, trip_id) SELECT vehicle_id, t, lat, lon, trip_id FROM _p")
    con.unregister("_p")
    con.execute("INSERT INTO trips (vehicle_id, trip_id, t_start, t_end, n_points, short, matched) "
                "VALUES (?, ?, ?, ?, ?, ?, FALSE)", [vehicle, trip, ts[0].to_pydatetime(),
                                                     ts[-1].to_pydatetime(), len(t), len(t) < 10])


def test_router_distances_equal_networkx(net, matcher, helsinki_network):
    """Bounded Dijkstra + cache give the exact shortest distances of the successor graph."""
    con = duckdb.connect(str(helsinki_network), read_only=True)
    succ = con.execute("SELECT segment_id, next_segment_id FROM segment_successors").fetchall()
    con.close()
    g = nx.DiGraph()
    idx = net.index
    for a, b in succ:
        ia, ib = idx[a], idx[b]
        # D(a -> b) = length of the segments strictly between: weight of the edge = length of b,
        # so D = path weight - length(b); U-turn edges carry the penalty as in the router.
        g.add_edge(ia, ib, weight=net.length[ib] + (matcher.router.uturn_penalty_m if net.rev[ia] == ib else 0.0))
    rng = np.random.default_rng(3)
    checked = 0
    for a in rng.choice(net.n, 25, replace=False):
        lengths = nx.single_source_dijkstra_path_length(g, int(a), cutoff=3000)
        for b in rng.choice(list(lengths), min(8, len(lengths)), replace=False):
            b = int(b)
            if b == a:
                continue
            want = lengths[b] - net.length[b]
            assert matcher.router.distance(int(a), b, 5000.0) == pytest.approx(want, abs=1e-6)
            path = matcher.router.path(int(a), b, 5000.0)
            assert sum(net.length[s] for s in path) + sum(
                matcher.router.uturn_penalty_m for x, y in zip((a, *path), (*path, b)) if net.rev[x] == y
            ) == pytest.approx(want, abs=1e-6)
            checked += 1
    assert checked > 100


@pytest.mark.parametrize("interval_s,sigma_m,floor", [(1.0, 5.0, 0.98), (5.0, 10.0, 0.96)])
def test_accuracy_on_synthetic_drives(net, matcher, interval_s, sigma_m, floor):
    """Random real-network drives with Gaussian noise: length-based precision and recall."""
    common = m_len = t_len = 0.0
    for seed in range(12):
        tr = make_trace(net, seed, 2000.0, interval_s, sigma_m)
        r = matcher.match("v", f"t{seed}", tr.t, tr.lon, tr.lat)
        s = score_trip([x[1] for x in r.rows], tr.truth, _lengths(net), [x[5] for x in r.rows],
                       tr.truth_fraction)
        common, m_len, t_len = common + s["common_m"], m_len + s["matched_m"], t_len + s["true_m"]
    assert common / m_len >= floor
    assert common / t_len >= floor


def test_rows_are_a_connected_route_with_consistent_times(net, matcher):
    tr = make_trace(net, 5, 2500.0, 1.0, 5.0)
    r = matcher.match("v", "t", tr.t, tr.lon, tr.lat)
    assert r.status == "ok" and r.n_pieces == 1
    segs = [x[1] for x in r.rows]
    for a, b in zip(segs, segs[1:]):
        assert b in net.succ_idx[net.succ_ptr[a]:net.succ_ptr[a + 1]], "consecutive segments must be successors"
        assert net.rev[a] != b, "no U-turn on a drive without one"
    t_enter = np.array([x[2] for x in r.rows])
    t_exit = np.array([x[3] for x in r.rows])
    assert t_enter[0] == tr.t[0] and t_exit[-1] == tr.t[-1]
    assert (t_exit >= t_enter).all() and np.allclose(t_exit[:-1], t_enter[1:])
    assert sum(x[6] for x in r.rows) == r.n_matched == len(tr.t)
    fr = np.array([x[5] for x in r.rows])
    assert ((fr > 0) & (fr <= 1)).all() and (fr[1:-1] == 1).all()


def test_stop_is_collapsed_without_spurious_uturn(net, matcher):
    """A car standing 2 min (noisy fixes around one spot) stays on its segment."""
    tr = make_trace(net, 7, 1500.0, 1.0, 4.0)
    k = len(tr.t) // 2
    rng = np.random.default_rng(0)
    stop_lon = tr.lon[k] + rng.normal(0, 2e-5, 120)
    stop_lat = tr.lat[k] + rng.normal(0, 1e-5, 120)
    lon = np.r_[tr.lon[:k], stop_lon, tr.lon[k:]]
    lat = np.r_[tr.lat[:k], stop_lat, tr.lat[k:]]
    t = tr.t[0] + np.arange(len(lon), dtype=float)
    r = matcher.match("v", "stop", t, lon, lat)
    assert r.status == "ok"
    segs = [x[1] for x in r.rows]
    assert all(net.rev[a] != b for a, b in zip(segs, segs[1:]))
    assert len(segs) == len(dict.fromkeys(segs)), "no segment driven twice"
    longest = max(x[3] - x[2] for x in r.rows)
    assert longest >= 120, "the stop shows as a long stay on one segment"


def test_bad_trips_get_a_status_and_others_still_match(helsinki_network_copy, net):
    from pipeline.db import connect
    from pipeline.match.stage import match_trips

    good = make_trace(net, 11, 2000.0, 1.0, 5.0)
    con = connect(helsinki_network_copy)
    _insert_trip(con, "car", "good", good.t, good.lon, good.lat)
    _insert_trip(con, "car", "offnet", good.t, good.lon + 0.5, good.lat)  # ~28 km east, in the sea
    _insert_trip(con, "car", "one", good.t[:1], good.lon[:1], good.lat[:1])
    jump = good.lon.copy()
    jump[::2] += 0.02  # every other fix ~1.1 km away: no car moves like that
    _insert_trip(con, "car", "jumpy", good.t, jump, good.lat)
    r = match_trips(con)
    q = dict(con.execute("SELECT trip_id, status FROM match_quality").fetchall())
    assert q["good"] == "ok"
    assert q["offnet"] == "off_network"
    assert q["one"] == "too_few_fixes"
    assert q["jumpy"] == "partial"  # the jumps are skipped as outliers, the rest matches
    n_fix, n_matched = con.execute("SELECT n_fixes, n_matched FROM match_quality WHERE trip_id = 'jumpy'").fetchone()
    assert n_fix // 2 - 2 <= n_matched <= n_fix // 2 + 2
    assert r["trips"] == 4 and r["matched"] >= 1
    assert con.execute("SELECT count(*) FROM trips WHERE NOT matched").fetchone()[0] == 0
    n = con.execute("SELECT count(*) FROM matched_segments WHERE trip_id = 'good'").fetchone()[0]
    assert n > 5
    assert con.execute("SELECT count(*) FROM matched_segments WHERE trip_id IN ('offnet', 'one')").fetchone()[0] == 0
    # Rerun: nothing left to match, tables unchanged.
    r2 = match_trips(con)
    assert r2["trips"] == 0
    assert con.execute("SELECT count(*) FROM matched_segments").fetchone()[0] == r["segments"]
    con.close()


def test_kernel_cache_stamp_is_stable():
    """Importing the matcher stamped the kernel sources; unchanged sources drop nothing (no
    recompiling on every start), so only an edit of a kernel module invalidates numba's cache."""
    from pipeline.match import trip

    assert trip.drop_stale_kernel_caches() is False


def test_grid_candidates_equal_brute_force(net):
    """The grid search finds exactly the segments a full scan finds: same set within the
    radius, same order (distance, then index), same distances and offsets (shapely)."""
    import shapely

    from pipeline.match.candidates import find_candidates

    rng = np.random.default_rng(3)
    v = net.xy[rng.integers(len(net.xy), size=150)]
    pts = np.vstack([v + rng.normal(0, 20, v.shape), v])  # near roads and exactly on vertices
    radius, k = 45.0, 6
    ptr, seg, off, dist = find_candidates(net, pts, radius, k)
    lines = net.lines
    for p, (x, y) in enumerate(pts):
        d_all = shapely.distance(lines, shapely.Point(x, y))
        near = np.flatnonzero(d_all <= radius)
        ref = near[np.lexsort((near, np.round(d_all[near], 9)))][:k]
        got = seg[ptr[p]:ptr[p + 1]]
        assert list(got) == list(ref), p
        np.testing.assert_allclose(dist[ptr[p]:ptr[p + 1]], d_all[ref], atol=1e-6)
        along = shapely.line_locate_point(lines[ref], shapely.Point(x, y))
        scale = net.length[ref] / np.maximum(net.geom_length[ref], 1e-9)
        np.testing.assert_allclose(off[ptr[p]:ptr[p + 1]], np.minimum(along * scale, net.length[ref]), atol=1e-4)
    # Far from every road: no candidate; NaN: no candidate, no crash.
    far = np.array([[net.xy[:, 0].max() + 5000.0, net.xy[:, 1].max() + 5000.0], [np.nan, np.nan]])
    ptr, seg, _, _ = find_candidates(net, far, radius, k)
    assert list(ptr) == [0, 0, 0] and len(seg) == 0


def test_dask_two_workers_identical_to_in_process(helsinki_network_copy, net, tmp_path):
    import shutil

    from pipeline.db import connect
    from pipeline.match import batches, stage

    con = connect(helsinki_network_copy)
    for seed in range(6):  # two vehicles: batches are cut per vehicle, each with its own sigma
        tr = make_trace(net, 100 + seed, 1500.0, 1.0, 5.0 + 5.0 * (seed % 2), t0=1.7e9 + 10000 * seed)
        _insert_trip(con, ("car", "van")[seed % 2], f"trip{seed}", tr.t, tr.lon, tr.lat)
    con.close()
    other = tmp_path / "other.duckdb"
    shutil.copyfile(helsinki_network_copy, other)
    old = batches.BATCH_POINTS
    batches.BATCH_POINTS = 300  # several batches, so both workers get work
    try:
        tables = []
        for db, workers in ((helsinki_network_copy, 1), (other, 2)):
            con = connect(db)
            r = stage.match_trips(con, workers=workers)
            assert r["matched"] == 6
            # Start-up is reported apart from matching; CPU seconds cover every batch.
            assert r["startup_s"] >= 0 and r["match_s"] > 0 and r["match_cpu_s"] > 0
            tables.append([con.execute(f"SELECT * EXCLUDE (run_id) FROM {t} ORDER BY ALL" if t == "match_quality"
                                       else f"SELECT * FROM {t} ORDER BY ALL").df()
                           for t in ("matched_segments", "match_quality")])
            con.close()
    finally:
        batches.BATCH_POINTS = old
    assert tables[0][1]["vehicle_id"].nunique() == 2 and tables[0][1]["sigma_m"].nunique() == 2
    for a, b in zip(*tables):
        pd.testing.assert_frame_equal(a, b)


def test_vehicle_batches_cut_per_trip_in_order(net):
    """Each trip's fixes are one slice of the vehicle's arrays; a trip without fixes gets empty
    arrays; a batch closes once it holds BATCH_POINTS fixes."""
    from pipeline.match import batches

    trips = [("car", f"t{i}") for i in range(4)]
    # trips are numbered 5..8; t6 has no fixes
    k = np.array([5, 5, 5, 7, 7, 8, 8, 8, 8])
    t = np.arange(len(k), dtype=float)
    old = batches.BATCH_POINTS
    batches.BATCH_POINTS = 4
    try:
        got = batches.vehicle_batches(trips, 5, k, t, t + 100, t + 200, 7.5)
    finally:
        batches.BATCH_POINTS = old
    flat = [item for b in got for item in b]
    assert [(v, tid) for v, tid, *_ in flat] == trips
    assert [len(item[2]) for item in flat] == [3, 0, 2, 4]
    assert flat[3][2].tolist() == [5.0, 6.0, 7.0, 8.0] and flat[3][3].tolist() == [105.0, 106.0, 107.0, 108.0]
    assert [len(b) for b in got] == [3, 1]  # 3 + 0 + 2 fixes reach 4: the batch closes
    assert all(item[5] == 7.5 for item in flat)


def test_vehicle_sigma_equals_the_estimate_from_every_fix(net):
    """Projecting only the fixes the estimate samples gives the same sigma as projecting all."""
    from pipeline.match.batches import SIGMA_FIXES, vehicle_sigma
    from pipeline.match.matcher import sigma_from_fixes

    trs = [make_trace(net, 300 + s, 3000.0, 0.2, 8.0) for s in range(8)]
    lon, lat = np.concatenate([tr.lon for tr in trs]), np.concatenate([tr.lat for tr in trs])
    lon[7] = np.nan  # a broken fix is left out by both
    assert len(lon) > 2 * SIGMA_FIXES
    want = sigma_from_fixes(net, net.to_metric(lon, lat), max_fixes=SIGMA_FIXES)
    assert vehicle_sigma(net, lon, lat) == want


def test_cli_match_and_eval(helsinki_network_copy, net, tmp_path, kerb):
    from pipeline.db import connect

    tr = make_trace(net, 21, 2000.0, 1.0, 5.0)
    con = connect(helsinki_network_copy)
    _insert_trip(con, "car", "c1", tr.t, tr.lon, tr.lat)
    con.close()
    cp = kerb("match", "--json", db=helsinki_network_copy)
    assert cp.returncode == 0, cp.stderr
    out = json.loads(cp.stdout)
    assert out["trips"] == 1 and out["status"] == {"ok": 1}
    truth = pd.DataFrame({"trip_id": "sim-1", "seq": range(len(tr.truth)),
                          "segment_id": net.segment_ids[tr.truth],
                          "t_enter": pd.to_datetime(tr.t[0], unit="s", utc=True),
                          "t_exit": pd.to_datetime(tr.t[-1], unit="s", utc=True)})
    tp = tmp_path / "truth.parquet"
    truth.to_parquet(tp)
    cp = kerb("match-eval", "--truth", str(tp), "--vehicle", "car", "--json", db=helsinki_network_copy)
    assert cp.returncode == 0, cp.stderr
    ev = json.loads(cp.stdout)
    assert ev["n_trips"] == 1 and ev["precision"] > 0.95 and ev["recall"] > 0.95
    cp = kerb("match-eval", "--truth", str(tmp_path / "missing.parquet"), db=helsinki_network_copy)
    assert cp.returncode == 2 and "truth file not found" in cp.stderr and "Traceback" not in cp.stderr
    cp = kerb("match", "--workers", "0", db=helsinki_network_copy)
    assert cp.returncode == 2 and "--workers" in cp.stderr
    cp = kerb("match", "--candidates", "0", db=helsinki_network_copy)
    assert cp.returncode == 2 and "--candidates 0" in cp.stderr and "Traceback" not in cp.stderr
    cp = kerb("match", "--scheduler", "tcp://127.0.0.1:9", db=helsinki_network_copy)
    assert cp.returncode == 2 and "--scheduler tcp://127.0.0.1:9" in cp.stderr and "Traceback" not in cp.stderr


def test_score_trip_by_length():
    lengths = {"a": 100.0, "b": 50.0, "c": 50.0, "x": 25.0}
    s = score_trip(["a", "b", "x"], ["a", "b", "c"], lengths)
    assert s["precision"] == pytest.approx(150 / 175)
    assert s["recall"] == pytest.approx(150 / 200)
    assert s["rmf"] == pytest.approx((50 + 25) / 200)
    half = score_trip(["a"], ["a"], lengths, matched_fraction=[0.5])
    assert half["precision"] == 1.0 and half["recall"] == pytest.approx(0.5)


def test_fixed_parameters_are_used(net):
    m = HmmMatcher(net, MatchParams(sigma_m=7.0, beta_m=3.0))
    tr = make_trace(net, 2, 1000.0, 1.0, 5.0)
    r = m.match("v", "t", tr.t, tr.lon, tr.lat)
    assert (r.sigma_m, r.beta_m) == (7.0, 3.0) and r.status == "ok"
