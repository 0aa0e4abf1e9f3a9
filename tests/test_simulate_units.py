"""Simulator parts that need no network: look-ahead mode switch, GPS artefacts, CAN encoding,
driver calendar and routes."""

from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pipeline.simulate import can as canmod
from pipeline.simulate import gps as gpsmod
from pipeline.simulate.driver import chi_square, choose_routes, has_uturn, trip_calendar
from pipeline.simulate.segmap import SegmentIndex
from pipeline.simulate.truth import segment_runs
from pipeline.sumo import ModeController, StepReading


def _index():
    # edge A (100 m): a0 [0,40), a1 [40,100); edge B (50 m): b0 [0,3) (a short piece), b1 [3,50)
    return SegmentIndex([("a0", "A", 0, 40), ("a1", "A", 40, 100), ("b0", "B", 0, 3), ("b1", "B", 3, 50)])


def _reading(edge, pos, v, idx=0):
    return StepReading(t=0, edge=edge, lane_pos=pos, route_index=idx, x=0, y=0, speed_ms=v, accel_ms2=0,
                       elec_wh=0, co2_mg=0, nox_mg=0, pmx_mg=0, fuel_mg=0, ev=False)


def test_segment_index_locate_and_internal_edges():
    ix = _index()
    assert ix.locate("A", 0) == "a0" and ix.locate("A", 39.9) == "a0" and ix.locate("A", 40) == "a1"
    assert ix.locate("A", 150) == "a1"  # past the last start: the last piece holds
    assert ix.locate(":J_0", 2.0, next_edge="B") == "b0"  # junction belongs to the next segment
    assert ix.locate("unknown", 1) is None


def test_look_ahead_sees_every_segment_the_step_can_reach():
    ctl = ModeController("v", ["A", "B"], _index(), lambda s, r: s == "b0", step_length=1.0)
    ctl._lengths.update({"A": 100.0, "B": 50.0})
    # 10 m/s, 90 m along A: the step may cross the junction and the 3 m piece b0 into b1
    assert set(ctl.reachable(0, "A", 90.0, 14.0)) == {"a1", "b0", "b1"}
    # on the junction: the next edge from its start
    assert set(ctl.reachable(0, ":J_0", 1.0, 2.0)) == {"b0"}
    # far from the boundary: only the current piece
    assert ctl.reachable(0, "A", 10.0, 5.0) == ["a0"]
    # the EV decision for b0 is taken while still on A, so the class is EV for the crossing step
    import pipeline.sumo as sumo_mod

    calls = []

    class _Veh:
        @staticmethod
        def setEmissionClass(vid, cls):
            calls.append(cls)

    fake = type("T", (), {"vehicle": _Veh})
    real = __import__("sys").modules.get("libsumo")
    __import__("sys").modules["libsumo"] = fake
    try:
        assert ctl.before_step(_reading("A", 10.0, 5.0)) is False
        assert ctl.before_step(_reading("A", 90.0, 10.0)) is True
    finally:
        if real is not None:
            __import__("sys").modules["libsumo"] = real
        else:
            del __import__("sys").modules["libsumo"]
    assert calls == [sumo_mod.PHEV_ICE_CLASS, sumo_mod.PHEV_EV_CLASS]


def _steps(n=400, seed=0):
    rng = np.random.default_rng(seed)
    t = 1_767_600_000.0 + np.arange(1, n + 1)
    v = np.clip(8 + rng.normal(0, 1, n).cumsum() * 0.1, 0, 15)
    v[100:140] = 0.0  # a stop at a light
    lat = 60.17 + np.cumsum(v) / 111_320.0
    return pd.DataFrame({"trip_id": "x", "t": t, "lat": lat, "lon": np.full(n, 24.94), "speed_ms": v,
                         "elec_wh": np.where(v > 0, 5.0, 0.3), "soc": np.linspace(0.9, 0.8, n),
                         "fuel_mg": np.zeros(n), "segment_id": "s", "ev": True,
                         "co2_mg": 0.0, "nox_mg": 0.0, "pmx_mg": 0.0})


def test_gps_error_and_artefacts():
    steps = _steps()
    model = gpsmod.GpsModel(sigma_m=5.0, outlier_rate=0.05, duplicate_rate=0.02, no_fix_trip_share=1.0,
                            dropout_rate=0.01)
    fixes, drops = gpsmod.sample_trip(steps, model, np.random.default_rng(1))
    kind = fixes["artefact"].to_numpy()
    normal = fixes[kind == ""]
    # position error ~ N(0, sigma) per axis
    truth_lat = np.interp(normal["t"], steps["t"], steps["lat"])
    err_n = (normal["lat"] - truth_lat) * 111_320.0
    assert 2.5 < err_n.std() < 8.0
    assert (kind[:1] == "no_fix").all() and ((fixes["lat"] == 0) == (kind == "no_fix")).all()
    assert (kind == "outlier").sum() > 3 and (kind == "duplicate").sum() >= 1 and drops
    # an outlier always follows a fix one interval earlier, so it is an impossible jump
    t = fixes["t"].to_numpy()
    for i in np.flatnonzero(kind == "outlier"):
        assert t[i] - t[i - 1] == pytest.approx(1.0)
        d = np.hypot((fixes["lat"].iat[i] - fixes["lat"].iat[i - 1]) * 111_320.0,
                     (fixes["lon"].iat[i] - fixes["lon"].iat[i - 1]) * 111_320.0 * np.cos(np.radians(60.17)))
        assert d > 70.0
    # duplicates repeat the previous record exactly
    for i in np.flatnonzero(kind == "duplicate"):
        assert fixes.iloc[i][["t", "lat", "lon"]].tolist() == fixes.iloc[i - 1][["t", "lat", "lon"]].tolist()
    frozen = fixes[kind == "frozen"]
    assert len(frozen) >= 10 and (frozen["speed_kmh"] == 0).all()
    assert frozen[["lat", "lon"]].nunique().max() <= 2  # pinned, not noisy


def test_can_frames_decode_and_integrate_to_sumo_energy(tmp_path):
    import cantools

    steps = _steps()
    db = canmod.load_dbc()
    frames = canmod.trip_frames(steps, 1.0, np.random.default_rng(0), db)
    path = tmp_path / "x.log"
    canmod.write_candump(path, frames)
    dbc = cantools.database.load_file(str(Path(canmod.DBC_PATH)))
    energy_wh = 0.0
    rates: dict[str, int] = {}
    for line in path.read_text().splitlines():
        _, ch, frame = line.split()
        fid, data = frame.split("#")
        msg = dbc.get_message_by_frame_id(int(fid, 16))
        rates[msg.name] = rates.get(msg.name, 0) + 1
        if msg.name == "BATTERY":
            sig = msg.decode(bytes.fromhex(data))
            energy_wh += sig["VOLTAGE"] * sig["CURRENT"] * 0.1 / 3600.0  # 10 Hz frames
    duration = len(steps)
    assert rates["SPEED"] == pytest.approx(10 * duration, abs=2) and rates["ENGINE"] == pytest.approx(2 * duration, abs=2)
    assert energy_wh == pytest.approx(steps["elec_wh"].sum(), rel=0.005)


def test_segment_runs_tile_and_fill_skipped_segments():
    steps = _steps(6)
    steps["segment_id"] = ["s1", "s1", "s3", "s3", "s4", "s4"]
    runs = segment_runs(steps, {"s1": True, "s2": True, "s3": False, "s4": False}, 1.0,
                        successors={"s1": {"s2"}, "s2": {"s3"}, "s3": {"s4"}}, lengths={"s2": 6.0})
    assert runs["segment_id"].tolist() == ["s1", "s2", "s3", "s4"]
    assert runs["n_steps"].tolist() == [2, 0, 2, 2]
    assert runs["mode"].tolist() == ["ev", "ev", "ice", "ice"]
    assert (runs["t_enter"].to_numpy()[1:] == runs["t_exit"].to_numpy()[:-1]).all()
    assert runs["elec_kwh"].sum() == pytest.approx(steps["elec_wh"].sum() / 1000)


def test_calendar_has_weekday_peaks_and_spans_the_days():
    ts = trip_calendar(2000, 28, "2026-01-05", random.Random(0))
    d = pd.to_datetime(pd.Series(ts), unit="s", utc=True)
    assert d.min() >= pd.Timestamp("2026-01-05", tz="UTC") and d.max() < pd.Timestamp("2026-02-02", tz="UTC")
    wk = d[d.dt.day_of_week < 5].dt.hour
    assert (wk.between(7, 8)).mean() > 0.25 and (wk.between(16, 18)).mean() > 0.25
    assert (d.dt.day_of_week < 5).mean() > 0.8


def test_routes_overlap_from_a_common_home():
    # a grid of edges "x_y>x'_y'"; fastest route = Manhattan path along x then y
    def find_route(a, b):
        (ax, ay), (bx, by) = (tuple(map(int, a.split("_"))), tuple(map(int, b.split("_"))))
        path = [f"{x}_{ay}" for x in range(ax, bx + (1 if bx >= ax else -1), 1 if bx >= ax else -1)]
        path += [f"{bx}_{y}" for y in range(ay + (1 if by >= ay else -1), by + (1 if by >= ay else -1), 1 if by >= ay else -1)]
        return path, 100.0 * (len(path) - 1)

    cands = sorted(f"{x}_{y}" for x in range(30) for y in range(30))
    home, routes = choose_routes(find_route, lambda e: 100.0, cands, random.Random(2), 4, (1500, 5000), 200)
    assert len(routes) == 4 and all(r[0] == home for r, _ in routes)
    def prefix(a, b):
        n = 0
        for x, y in zip(a, b):
            if x != y:
                break
            n += 1
        return n

    for i, (r, _) in enumerate(routes[1:], 1):
        assert max(prefix(r, o) for o, _ in routes[:i]) >= 2  # >= 200 m shared with an earlier route
    assert has_uturn(["1#0", "-1#0"]) and not has_uturn(["1#0", "2#0"])
    c = chi_square([80, 60, 40, 20], [0.4, 0.3, 0.2, 0.1])
    assert c["chi2"] == pytest.approx(0.0) and c["p_value"] == pytest.approx(1.0)


def test_candump_gzip_is_reproducible(tmp_path):
    import gzip

    frames = canmod.trip_frames(_steps(30), 1.0, np.random.default_rng(0), canmod.load_dbc())
    a, b, plain = tmp_path / "a.log.gz", tmp_path / "b.log.gz", tmp_path / "p.log"
    for p in (a, b, plain):
        assert canmod.write_candump(p, frames) == len(frames)
    assert a.read_bytes() == b.read_bytes()
    assert gzip.decompress(a.read_bytes()) == plain.read_bytes()


def test_config_errors_name_the_option(tmp_path):
    from pipeline.errors import KerbError
    from pipeline.simulate.stage import DriveConfig, _validate

    ok = tmp_path / "f.csv"
    ok.write_text("x\n")
    for kw, word in [({"vehicle_id": "a b"}, "--vehicle"), ({"sampling_s": -1}, "--sampling-s"),
                     ({"routes": 0}, "--routes"), ({"footfall": ok}, "--footfall-locations"),
                     ({"footfall": tmp_path / "missing.csv", "footfall_locations": ok}, "file not found")]:
        cfg = DriveConfig(**{"vehicle_id": "v", "out_dir": tmp_path, **kw})
        with pytest.raises(KerbError, match=word):
            _validate(cfg)


def _grid_routes():
    """A 30 x 30 grid of 100 m edges "x_y"; fastest route = Manhattan path along x then y."""
    def find_route(a, b):
        (ax, ay), (bx, by) = (tuple(map(int, a.split("_"))), tuple(map(int, b.split("_"))))
        sx, sy = (1 if bx >= ax else -1), (1 if by >= ay else -1)
        path = [f"{x}_{ay}" for x in range(ax, bx + sx, sx)] + [f"{bx}_{y}" for y in range(ay + sy, by + sy, sy)]
        return path, 100.0 * (len(path) - 1)

    # edge "x_y" sits x * 100 m east and y * 100 m north of (53.30, -6.30)
    pos = {f"{x}_{y}": (53.30 + y * 100.0 / 111_195.0, -6.30 + x * 100.0 / (111_195.0 * 0.5977))
           for x in range(30) for y in range(30)}
    return find_route, sorted(pos), pos


def test_home_near_puts_the_driver_within_the_radius():
    from pipeline.errors import KerbError
    from pipeline.simulate.driver import distance_m, edges_near, plan_driver

    find_route, cands, pos = _grid_routes()
    centre = pos["25_25"]
    kw = dict(seed=3, n_trips=40, days=10, one_off_share=0.2)
    free = plan_driver("v", find_route, lambda e: 100.0, cands, **kw)
    homes, dests = edges_near(pos, centre, 250.0), edges_near(pos, centre, 1200.0)
    assert "25_25" in homes and all(distance_m(centre, pos[e]) <= 250.0 for e in homes)
    placed = plan_driver("v", find_route, lambda e: 100.0, cands, home_candidates=homes, dest_candidates=dests,
                         placement={"home_radius_m": 250.0}, **kw)
    again = plan_driver("v", find_route, lambda e: 100.0, cands, home_candidates=homes, dest_candidates=dests, **kw)
    assert distance_m(centre, pos[placed.home_edge]) <= 250.0
    assert distance_m(centre, pos[free.home_edge]) > 250.0  # the option changed the choice
    assert placed.home_edge == again.home_edge and placed.trips == again.trips  # deterministic for a seed
    assert placed.params["placement"] == {"home_radius_m": 250.0} and "placement" not in free.params
    ends = {t.edges[-1] for t in placed.trips}
    assert ends <= set(dests) and any(t.route_k == 0 for t in placed.trips)  # one-offs stay inside too
    with pytest.raises(KerbError, match=r"no drivable edge within 30 m \(the nearest is \d+ m away\)"):
        edges_near(pos, (53.20, -6.30), 30.0)
    with pytest.raises(KerbError, match="radius"):
        edges_near(pos, centre, 0.0)


def test_dest_radius_needs_home_near(tmp_path):
    from pipeline.errors import KerbError
    from pipeline.simulate.stage import DriveConfig, _validate

    with pytest.raises(KerbError, match="--dest-radius-m needs --home-near"):
        _validate(DriveConfig(vehicle_id="v", out_dir=tmp_path, dest_radius_m=500.0))
    with pytest.raises(KerbError, match="--home-radius-m"):
        _validate(DriveConfig(vehicle_id="v", out_dir=tmp_path, home_near=(53.3, -6.2), home_radius_m=-1.0))
