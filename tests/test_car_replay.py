"""The car runtime on ``kerb validate``'s own drives: a small simulated history on the real
Helsinki network, ``kerb validate --strategies shipped --record-streams`` (SUMO replay with
walkers, the car's 1 Hz NMEA + energy feed recorded per trip with the signed export), then every
recorded trip through ``kerb vehicle run`` and its decisions against the replay's."""

from __future__ import annotations

import json
import shutil

import pytest

from tests.history import BUDGET, simulated_history
from tests.support import run_kerb

TRIPS = 3


@pytest.fixture(scope="module")
def recorded(helsinki_network, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("car_replay")
    db = tmp / "kerb.duckdb"
    shutil.copyfile(helsinki_network, db)
    simulated_history(db, tmp)
    out = tmp / "streams"
    cp = run_kerb("--json", "validate", "--strategies", "shipped", "--trips", str(TRIPS), "--budget-kwh", str(BUDGET),
                  "--walker-cap", "20", "--record-streams", str(out), db=db)
    assert cp.returncode == 0, cp.stderr
    return out, json.loads(cp.stdout)


def test_streams_recorded_per_trip(recorded):
    from pipeline.car.agreement import read_feed
    from pipeline.car.policy import load_policy
    from pipeline.car.streams import read_fixes

    out, res = recorded
    man = json.loads((out / "manifest.json").read_text())
    assert res["recorded_streams"]["trips"] == len(man["trips"]) == res["held_out_trips"] == TRIPS
    # The export the replay loaded, signed: the car's loader verifies it with the recorded key.
    pol = load_policy(man["export"], man["public_key"])
    assert pol.budget_kwh == BUDGET
    for t in man["trips"]:
        rep = json.loads((out / f"{t['name']}.replay.json").read_text())
        fixes = list(read_fixes(open(out / f"{t['name']}.nmea")))
        assert len(fixes) == rep["fixes"] == len(rep["modes"]) > 30
        assert all(b.t - a.t == pytest.approx(1.0) for a, b in zip(fixes, fixes[1:]))  # 1 Hz
        assert {f.speed_ms is not None for f in fixes} == {True}
        ft, fe = read_feed(out / f"{t['name']}.energy.csv")
        assert fe[0] == 0.0 and fe[-1] == pytest.approx(rep["energy_used_kwh"], abs=1e-9)
        assert ft[0] <= fixes[0].t and ft[-1] >= fixes[-1].t
        assert rep["decisions"] and rep["decisions"][0]["energy_left_kwh"] == pytest.approx(BUDGET)
        assert time_hour(fixes[0].t) == rep["hour"]  # the car reads the replay's hour off the clock


def time_hour(t: float) -> int:
    import time

    return time.gmtime(t).tm_hour


def test_runtime_decisions_equal_the_replays(recorded):
    from pipeline.car.agreement import compare_dir

    out, _ = recorded
    res = compare_dir(out)
    s = res["summary"]
    assert s["decisions"] >= 30
    assert s["x_equal_share"] >= 0.85, res["trips"]
    assert s["x_equal_within_lag_share"] >= 0.9
    assert s["x_equal_within_lag_share"] >= s["x_equal_share"]
    assert s["lag_s_median"] is not None and abs(s["lag_s_median"]) <= 1.0
    # Per-second mode: the 1 Hz fixes put the switch at a head's end up to a second from the
    # replay's step, at every electric head (3 trips, 0.895 while moving with the mean-energy policy).
    assert s["mode_agree_moving_share"] >= 0.85 and s["mode_agree_share"] >= 0.8
    assert s["overruns"] == 0 and s["ev_with_no_energy_left"] == 0
    assert s["closed_loop_overruns"] == 0 and 0 < s["closed_loop_max_used_over_budget"] <= 1.0
    assert sum(s["causes"].values()) == s["disagreements"]


def test_cli_gives_the_same_decisions(recorded):
    from pipeline.car.agreement import run_recorded

    out, _ = recorded
    man = json.loads((out / "manifest.json").read_text())
    t = man["trips"][0]
    nmea, feed = out / f"{t['name']}.nmea", out / f"{t['name']}.energy.csv"
    cp = run_kerb("vehicle", "run", man["export"], "--public-key", man["public_key"], "--gps", str(nmea),
                  "--energy", str(feed), "--budget-kwh", str(BUDGET), "--trace")
    assert cp.returncode == 0, cp.stderr
    lines = [json.loads(x) for x in cp.stdout.splitlines()]
    assert lines == run_recorded(man["export"], man["public_key"], nmea, feed, BUDGET)
    assert any("asked" in d for d in lines)


def test_disagreements_are_split_by_cause(recorded):
    """The classifier on a real recorded trip, with the runtime's answers altered one way each."""
    from pipeline.car.agreement import compare_trip, planned_x, read_feed, run_recorded
    from pipeline.car.policy import load_policy

    out, _ = recorded
    man = json.loads((out / "manifest.json").read_text())
    pol = load_policy(man["export"], man["public_key"])
    for t in man["trips"]:
        rep = json.loads((out / f"{t['name']}.replay.json").read_text())
        feed = read_feed(feed_path(out, t))
        lines = run_recorded(man["export"], man["public_key"], out / f"{t['name']}.nmea", feed_path(out, t), BUDGET)
        # A decision with a fraction strictly inside (0, 1) that the runtime made too: it moves
        # with the energy left.
        asked = {a[0] for line in lines for a in line.get("asked", ())}
        frac = [d for d in rep["decisions"] if 0.0 < d["x"] < 1.0 and d["segment_id"] in asked]
        if frac:
            break
    else:
        pytest.skip("no fractional decision in the recorded trips")
    d = frac[0]
    seg, pre = d["segment_id"], _prefix(rep, d["segment_id"])
    base = compare_trip(rep, lines, pol, feed)
    assert base["decisions"] == len(rep["decisions"])

    def altered(fn):
        new = []
        for line in lines:
            line = dict(line)
            if "asked" in line:
                line["asked"] = [fn(a) if a[0] == seg else a for a in line["asked"]]
            new.append(line)
        return {r["segment_id"]: r for r in compare_trip(rep, new, pol, feed)["rows"]}[seg]

    # energy: the same moment, 10 Wh less left than the replay's battery
    row = altered(lambda a: [seg, planned_x(pol, seg, d["energy_left_kwh"] - 0.01, rep["hour"], pre),
                             d["energy_left_kwh"] - 0.01, d["t"], *a[4:]])
    assert row["cause"] == "energy"
    # wrong segment: an answer the replay's prefix cannot give
    row = altered(lambda a: [seg, 1.0, *a[2:]])
    assert row["cause"] == "wrong_segment"
    # never decided: wrong segment as well
    row = altered(lambda a: ["elsewhere", *a[1:]])
    assert row["cause"] == "wrong_segment" and not row["decided"]
    # lag: asked later, with the replay's own battery then (the same decision, later)
    ft, fe = feed
    for t_k in ft:
        left = BUDGET - fe[max(i for i, t in enumerate(ft) if t <= t_k + 1e-6)]
        x = planned_x(pol, seg, left, rep["hour"], pre)
        if t_k > d["t"] + 1 and abs(x - d["x"]) > 1e-6 and time_hour(t_k) == rep["hour"]:
            break
    else:
        pytest.skip("the decision does not change later in the trip")
    row = altered(lambda a: [seg, x, left, t_k, False, pre])
    assert row["cause"] == "lag" and row["lag_s"] > 1


def feed_path(out, t):
    return out / f"{t['name']}.energy.csv"


def _prefix(rep: dict, seg: str) -> list[str]:
    out = []
    for d in rep["decisions"]:
        if not out or out[-1] != d["segment_id"]:
            out.append(d["segment_id"])
        if d["segment_id"] == seg:
            return out
    raise AssertionError(seg)


def test_record_streams_needs_the_shipped_strategy(recorded, tmp_path, helsinki_network_copy):
    cp = run_kerb("validate", "--strategies", "none_opt", "--record-streams", str(tmp_path / "s"),
                  db=helsinki_network_copy)
    assert cp.returncode != 0
    assert "Traceback" not in cp.stderr and "include 'shipped'" in cp.stderr
