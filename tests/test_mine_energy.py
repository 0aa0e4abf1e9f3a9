"""Mining: electric energy per segment from CAN signals over matched traversals, and fleet flows."""

from __future__ import annotations

from datetime import datetime, timedelta, timezone

import numpy as np
import pytest

from pipeline.db import connect
from pipeline.mine.energy import traversal_energy
from pipeline.mine.stage import mine

T0 = datetime(2026, 1, 5, 8, 0, tzinfo=timezone.utc)
# segment -> (length m, highway, seconds to drive it)
SEGS = {"a": (100.0, "residential", 20), "b": (200.0, "residential", 20), "c": (150.0, "primary", 10),
        "d": (120.0, "residential", 12), "e": (300.0, "primary", 30), "f": (80.0, "residential", 10)}


def build(con, trips):
    """Write segments, matched trips and 1 Hz CAN signals.

    ``trips``: list of (segments, {segment: (power_kw, ev, volts[, fraction])}) — with volts
    the decoder gave only V and I (I = P / V), without (None) only hv_power_kw.
    """
    con.executemany("INSERT INTO segments (segment_id, length_m, highway) VALUES (?, ?, ?)",
                    [(s, L, h) for s, (L, h, _) in SEGS.items()])
    ms, sig = [], []
    for k, (segs, spec) in enumerate(trips):
        t = T0 + timedelta(hours=k)
        for i, s in enumerate(segs):
            dur = SEGS[s][2]
            ms.append(("v1", f"t{k}", i, s, t, t + timedelta(seconds=dur), 0, spec[s][3] if len(spec[s]) > 3 else 1.0, dur))
            p, ev, volts = spec[s][:3]
            for j in range(dur):
                amps = p * 1000 / volts if volts else None
                sig.append(("v1", t + timedelta(seconds=j), SEGS[s][0] / dur * 3.6, not ev,
                            amps, volts, None if volts else p, ev))
            t += timedelta(seconds=dur)
        # a closing sample at the trip end, so the last window is covered
        sig.append(("v1", t, 0.0, False, 0.0, 300.0, None, True))
    con.executemany("INSERT INTO matched_segments VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)", ms)
    con.executemany(
        "INSERT INTO can_signals (vehicle_id, t, speed_kmh, engine_running, hv_current_a, hv_voltage_v, hv_power_kw, ev_mode) "
        "VALUES (?, ?, ?, ?, ?, ?, ?, ?)", sig)


def test_segment_energy_from_aligned_signals(tmp_db):
    con = connect(tmp_db)
    powers = [8.0, 10.0, 12.0, 20.0]
    trips = []
    for p in powers:
        trips.append((["a", "b", "c", "d", "e", "f"], {
            "a": (p, True, None), "b": (2 * p, True, 350.0), "c": (5.0, False, 300.0),
            "d": (p, True, 300.0), "e": (p, True, 300.0), "f": (p, True, 300.0, 0.4)}))
    # One trip where the engine comes on halfway through "a": that traversal is not electric.
    trips.append((["a", "e"], {"a": (50.0, True, 300.0), "e": (6.0, True, 300.0)}))
    build(con, trips)
    con.execute("UPDATE can_signals SET engine_running = true, ev_mode = false WHERE t = ?",
                [T0 + timedelta(hours=4, seconds=10)])

    # Waiting at a light on "d" in trip 0: ingest's ev_mode is false (not moving), engine still off.
    con.execute("UPDATE can_signals SET speed_kmh = 0, ev_mode = false WHERE t = ?", [T0 + timedelta(seconds=55)])

    trav = traversal_energy(con, "v1")
    assert trav[(trav.trip_id == "t0") & (trav.segment_id == "d")].electric.iloc[0]
    first = trav[(trav.trip_id == "t0") & (trav.segment_id == "a")].iloc[0]
    # 8 kW for 20 s = 160 kJ; the step into "b" (16 kW) is outside the window.
    assert first.kwh == pytest.approx(8.0 * 20 / 3600, rel=0.03) and first.electric
    assert not trav[(trav.segment_id == "c")].electric.any()
    assert not trav[(trav.segment_id == "f")].electric.any()  # 40 % covered
    assert not trav[(trav.trip_id == "t4") & (trav.segment_id == "a")].electric.iloc[0]

    res = mine(con)
    e = res["energy"]["v1"]
    assert e["segments_observed"] == 4 and e["segments_model"] == 2
    rows = {r[0]: r[1:] for r in con.execute(
        "SELECT segment_id, n, mean_kwh, max_kwh, p90_kwh, std_kwh, source FROM segment_energy").fetchall()}
    want = np.array(powers) * 20 / 3600
    n, mean, mx, p90, std, src = rows["a"]
    assert n == 4 and src == "observed"
    assert mean == pytest.approx(want.mean(), rel=0.05) and mx == pytest.approx(want.max(), rel=0.05)
    assert p90 == pytest.approx(np.percentile(want, 90), rel=0.05) and std == pytest.approx(want.std(), rel=0.1)
    # "b" has power only as V and I: same integral.
    assert rows["b"][1] == pytest.approx((2 * np.array(powers) * 20 / 3600).mean(), rel=0.05)
    # "e" includes the fifth trip (6 kW for 30 s).
    assert rows["e"][0] == 5
    for s in ("c", "f"):
        n, mean, mx, p90, std, src = rows[s]
        assert src == "model" and n == 0 and mean > 0 and mx >= mean and std is None
    # Rerun: same rows.
    mine(con)
    assert con.execute("SELECT count(*) FROM segment_energy").fetchone()[0] == 6


def test_fleet_flow_is_relative_per_hour(tmp_db):
    con = connect(tmp_db)
    rows = []
    # Hour 8: segment x driven 3 times, y once -> mean 2 -> flows 1.5 and 0.5.
    for k, segs in enumerate([["x", "y"], ["x"], ["x"]]):
        for i, s in enumerate(segs):
            t = T0 + timedelta(minutes=10 * k + i)
            rows.append((f"v{k}", "t", i, s, t, t + timedelta(seconds=30), 0, 1.0, 3))
    con.executemany("INSERT INTO matched_segments VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)", rows)
    res = mine(con)
    assert res["flow_segments"] == 2
    f = dict(con.execute("SELECT segment_id, flow FROM segment_flow WHERE hour = 8").fetchall())
    assert f == pytest.approx({"x": 1.5, "y": 0.5})


def test_flow_from_sumo_edgedata_takes_precedence(tmp_db, tmp_path):
    con = connect(tmp_db)
    con.executemany("INSERT INTO segment_sumo (segment_id, sumo_edge_id, overlap_m) VALUES (?, ?, ?)",
                    [("x", "E1", 50.0), ("y", "E2", 40.0), ("y", "E3", 10.0)])
    t = T0
    con.execute("INSERT INTO matched_segments VALUES ('v', 't', 0, 'x', ?, ?, 0, 1.0, 3)", [t, t + timedelta(seconds=9)])
    xml = tmp_path / "cars.xml"
    xml.write_text('<meandata><interval begin="28800" end="32400">'
                   '<edge id="E1" entered="30"/><edge id="E2" entered="10"/><edge id="E3" entered="50"/>'
                   '<edge id="E9" entered="5"/></interval></meandata>')
    res = mine(con, flow_edgedata=xml)
    assert res["flow_edgedata_unknown_edges"] == 1
    f = {s: (v, src) for s, v, src in con.execute("SELECT segment_id, flow, source FROM segment_flow WHERE hour = 8").fetchall()}
    # y: overlap-weighted (40*10 + 10*50) / 50 = 18 vehicles; x: 30; mean 24.
    assert f == {"x": (pytest.approx(30 / 24), "edgedata"), "y": (pytest.approx(18 / 24), "edgedata")}


def test_model_max_is_finite_when_an_observed_segment_regenerates(tmp_db):
    """A downhill segment with mean energy <= 0 once made the median max/mean ratio NaN, so every
    model row got max_kwh NaN (Robust's LP failed on it, None-Opt went all electric)."""
    con = connect(tmp_db)
    trips = [(["a", "b", "c", "d", "e", "f"], {
        "a": (p, True, None), "b": (-6.0, True, 300.0), "c": (5.0, False, 300.0),
        "d": (p, True, 300.0), "e": (1.5 * p, True, 300.0), "f": (p, True, 300.0, 0.4)})
        for p in (8.0, 10.0, 12.0)]
    build(con, trips)
    mine(con)
    rows = {r[0]: r[1:] for r in con.execute(
        "SELECT segment_id, mean_kwh, max_kwh, source FROM segment_energy").fetchall()}
    assert rows["b"][0] < 0 and rows["b"][2] == "observed"  # regenerating
    for s in ("c", "f"):
        mean, mx, src = rows[s]
        assert src == "model" and np.isfinite(mx) and mx >= mean >= 0
