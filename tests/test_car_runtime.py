"""The car runtime on a simulated Helsinki history (SUMO drives, kerb's GPS CSV + candump), planned
and exported by the normal chain: segment choice against the simulator's truth, the decision
stream's contract, the budget guard, and every fault answered ``hybrid`` with its reason."""

from __future__ import annotations

import csv
import io
import json
import socket
import threading
from pathlib import Path

import pandas as pd
import pytest

from tests.car_fixtures import OBD_PIDS, build_export, obd_poll_lines
from tests.history import BUDGET
from tests.support import REPO, run_kerb, shared_path

KEYS = {"t", "segment_id", "x", "mode", "energy_left_kwh", "reason"}


@pytest.fixture(scope="module")
def world(helsinki_network, tmp_path_factory):
    w = build_export(helsinki_network, tmp_path_factory.mktemp("car"))
    w["day"] = sorted((w["sim"] / "gps").glob("*.csv"))[0]
    w["can"] = w["sim"] / "can" / (w["day"].stem + ".log")
    return w


def _run(world, gps_text: str | None = None, can_text: str | None = None, export=None, **kw):
    """The runtime through the library (same wiring as the CLI), decisions as dicts."""
    from pipeline.car.loop import run
    from pipeline.car.session import open_session

    gps_lines = io.StringIO(gps_text if gps_text is not None else world["day"].read_text())
    can_lines = io.StringIO(can_text if can_text is not None else world["can"].read_text())
    kw.setdefault("public_key", world["public_key"])
    kw.setdefault("budget_kwh", BUDGET)
    s = open_session(export or world["export"], "-", gps_lines=gps_lines, can_lines=can_lines,
                     dbc=world["sim"] / "kerb_phev.dbc", signals=world["sim"] / "kerb_phev_signals.toml", **kw)
    out: list[dict] = []
    run(s.runtime, s.fixes, s.readings, lambda line: out.append(json.loads(line)))
    return out, s


def _rows(world) -> list[dict]:
    with open(world["day"]) as f:
        return list(csv.DictReader(f))


def _csv(rows: list[dict]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=["vehicle_id", "t", "lat", "lon", "speed_kmh"], lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    return buf.getvalue()


def _true_segment_at(world, times: pd.Series) -> list:
    truth = world["truth"]
    out = []
    for t in pd.to_datetime(times, unit="s", utc=True):
        hit = truth[(truth["t_enter"] <= t) & (truth["t_exit"] >= t)]
        out.append(set(hit["segment_id"]))
    return out


def test_cli_replay_contract_and_segment_choice(world, tmp_path):
    cp = run_kerb("vehicle", "run", str(world["export"]), "--public-key", str(world["public_key"]),
                  "--gps", str(world["day"]), "--can", str(world["can"]),
                  "--dbc", str(world["sim"] / "kerb_phev.dbc"), "--signals", str(world["sim"] / "kerb_phev_signals.toml"),
                  "--budget-kwh", str(BUDGET))
    assert cp.returncode == 0, cp.stderr
    rows = [json.loads(line) for line in cp.stdout.splitlines()]
    fixes = _rows(world)
    assert all(KEYS <= set(r) for r in rows)
    assert all(r["mode"] in ("ev", "hybrid") for r in rows)
    on_fix = [r for r in rows if r["reason"] != "stale_gps"]
    assert len(on_fix) == len(fixes)  # one decision per fix
    # Segment choice against the simulator's truth (the fix time inside a true segment's span).
    truth = _true_segment_at(world, pd.Series([r["t"] for r in on_fix]))
    judged = [(r["segment_id"], tr) for r, tr in zip(on_fix, truth) if tr]
    share = sum(s in tr for s, tr in judged) / len(judged)
    assert share >= 0.85, share
    # EV only where the plan gives a fraction, and only while energy is left.
    ev = [r for r in rows if r["mode"] == "ev"]
    assert ev and all(r["energy_left_kwh"] > 0 for r in ev)
    assert all(r["x"] > 0 for r in ev if r["reason"] == "plan")
    assert {r["reason"] for r in ev} <= {"plan", "lookahead"}
    # The day holds several trips: each one starts with the whole budget.
    starts = [r for r, prev in zip(on_fix[1:], on_fix) if r["t"] - prev["t"] > 300]
    assert starts and all(abs(r["energy_left_kwh"] - BUDGET) < 0.01 for r in starts)


def test_budget_never_exceeded_in_closed_loop(world):
    """The energy feed follows the runtime's own modes (EV draws, hybrid does not): used <= budget."""
    from pipeline.car.runtime import CarRuntime
    from pipeline.car.policy import load_policy
    from pipeline.car.streams import Fix

    pol = load_policy(world["export"], world["public_key"], budget_kwh=BUDGET)
    rt = CarRuntime(pol)
    used, draw = 0.0, 0.004  # kWh per EV second: the budget lasts 55 s of EV driving
    n_ev = 0
    for r in _rows(world):
        t = pd.Timestamp(r["t"]).timestamp()
        rt.on_energy(t, used)
        d = rt.on_fix(Fix(t, float(r["lat"]), float(r["lon"]), float(r["speed_kmh"]) / 3.6))
        if d["mode"] == "ev":
            used += draw
            n_ev += 1
        if d["reason"] == "budget_spent":
            break
    assert n_ev > 10 and used <= BUDGET + 1e-9
    assert rt.spent


def test_gps_gap_of_60_s_is_stale(world):
    rows = _rows(world)
    cut = [r for r in rows if not (60 < (pd.Timestamp(r["t"]) - pd.Timestamp(rows[0]["t"])).total_seconds() <= 120)]
    out, _ = _run(world, _csv(cut))
    stale = [d for d in out if d["reason"] == "stale_gps"]
    assert len(stale) >= 1 and all(d["mode"] == "hybrid" for d in stale)
    t0 = pd.Timestamp(rows[0]["t"]).timestamp()
    assert abs(stale[0]["t"] - (t0 + 60 + 10)) < 1.5  # 10 s after the last fix before the gap
    after = [d for d in out if d["t"] > t0 + 121][:30]
    assert sum(d["segment_id"] is not None for d in after) >= 25  # re-located after the gap


def test_fix_500_m_off_is_an_outlier(world):
    rows = _rows(world)
    k = 40
    bad = dict(rows[k], lat=f"{float(rows[k]['lat']) + 500 / 111_320:.7f}")
    out, _ = _run(world, _csv(rows[:k] + [bad] + rows[k + 1:]))
    t_bad = pd.Timestamp(bad["t"]).timestamp()
    d = next(d for d in out if abs(d["t"] - t_bad) < 1e-6 and d["reason"] != "stale_gps")
    assert d["mode"] == "hybrid" and d["reason"] == "gps_outlier" and d["segment_id"] is None
    nxt = next(d for d in out if d["t"] > t_bad)
    assert nxt["segment_id"] is not None  # the track goes on where it was


def test_car_off_the_plan_then_relocks(world):
    """A detour 1.5 km east of every planned segment: off_plan there, back on the plan after."""
    rows = _rows(world)
    a, b = 60, 120
    shifted = [dict(r, lon=f"{float(r['lon']) + 1500 / 55_500:.7f}") for r in rows[a:b]]
    # Let the car drive there and back at a believable pace: stretch the time stamps.
    out, _ = _run(world, _csv(rows[:a] + shifted + rows[b:]))
    ts = [pd.Timestamp(r["t"]).timestamp() for r in rows]
    mid = [d for d in out if ts[a + 5] <= d["t"] <= ts[b - 1]]
    assert mid and all(d["mode"] == "hybrid" for d in mid)
    assert sum(d["reason"] == "off_plan" for d in mid) >= 0.9 * len(mid)
    back = [d for d in out if ts[b + 3] <= d["t"] <= ts[b + 20]]
    assert sum(d["segment_id"] is not None and d["reason"] != "off_plan" for d in back) >= 0.8 * len(back)


@pytest.mark.parametrize("damage", ["flip", "truncate"])
def test_altered_or_truncated_export_is_hybrid(world, tmp_path, damage):
    raw = bytearray(world["export"].read_bytes())
    if damage == "flip":
        raw[-10] ^= 0x40
    else:
        raw = raw[: len(raw) // 2]
    bad = tmp_path / "bad.kerb"
    bad.write_bytes(bytes(raw))
    out, s = _run(world, export=bad)
    assert out and all(d["mode"] == "hybrid" for d in out)
    assert {d["reason"] for d in out} == {"invalid_export", "stale_gps"}  # stale: the gaps between trips
    assert s.runtime.error and "bad.kerb" in s.runtime.error
    cp = run_kerb("vehicle", "run", str(bad), "--public-key", str(world["public_key"]), "--gps", str(world["day"]),
                  "--budget-kwh", "0.22")
    assert cp.returncode != 0 and cp.stderr.count("\n") <= 3 and "Traceback" not in cp.stderr
    assert "bad.kerb" in cp.stderr.splitlines()[-1]
    lines = [json.loads(x) for x in cp.stdout.splitlines()]
    assert lines and {d["reason"] for d in lines} == {"invalid_export", "stale_gps"}


def _signed_export(world, tmp_path, name: str, **kw) -> Path:
    """Another export of the same vehicle (``key``, ``valid_days`` as ``kerb export``)."""
    from pipeline.db import connect
    from pipeline.export.stage import export_vehicle

    con = connect(world["db"])
    try:
        return Path(export_vehicle(con, "car1", tmp_path / name, "expected", **kw)["path"])
    finally:
        con.close()


def test_forged_foreign_key_expired_and_rolled_back_exports_are_hybrid(world, tmp_path):
    """h-14's container refuses them; the runtime answers hybrid/invalid_export with the reason."""
    import json as js

    from pipeline.keys import init_keys

    # Forged: every threshold edited, digests recomputed, the old signature kept.
    raw = world["export"].read_bytes()
    nl = raw.index(b"\n", 14)
    hdr = js.loads(raw[14:nl])
    hdr["vehicle_id"] = "someone-else"
    from pipeline.carfile import header_digest

    hdr["header_sha256"] = header_digest(hdr)
    forged = tmp_path / "forged.kerb"
    forged.write_bytes(raw[:14] + js.dumps(hdr, sort_keys=True, separators=(",", ":")).encode() + raw[nl:])
    other = init_keys(tmp_path / "other")
    foreign = _signed_export(world, tmp_path, "foreign.kerb", key=other["private_key"])
    unsigned = _signed_export(world, tmp_path, "unsigned.kerb")
    expired = _signed_export(world, tmp_path, "expired.kerb", key=str(world["public_key"]).replace(
        "kerb-signing.pub", "kerb-signing.key"), valid_days=1e-9)
    gps = "\n".join(world["day"].read_text().splitlines()[:40]) + "\n"
    for f, why in ((forged, "signature"), (foreign, "another key"), (unsigned, "unsigned"), (expired, "expired")):
        out, s = _run(world, gps, export=f)
        # (stale_gps: the day's CAN log goes on after these 40 fixes)
        assert out and {d["reason"] for d in out} == {"invalid_export", "stale_gps"}, f
        assert all(d["mode"] == "hybrid" for d in out)
        assert why in s.runtime.error, (f, s.runtime.error)
    # Rollback: the car accepts a newer export (state file moves forward), then refuses the old one.
    state = tmp_path / "car-state.json"
    newer = _signed_export(world, tmp_path, "newer.kerb", key=str(world["public_key"]).replace(
        "kerb-signing.pub", "kerb-signing.key"))
    out, _ = _run(world, gps, export=newer, state=state)
    assert "invalid_export" not in {d["reason"] for d in out} and state.exists()
    out, s = _run(world, gps, state=state)
    assert {d["reason"] for d in out} == {"invalid_export", "stale_gps"} and "older" in s.runtime.error


def test_can_bus_without_the_battery_signal(world):
    text = world["can"].read_text()
    no_batt = "".join(line for line in text.splitlines(keepends=True) if " 3B0#" not in line)
    assert len(no_batt) < len(text)
    out, _ = _run(world, can_text=no_batt)
    assert out and all(d["mode"] == "hybrid" for d in out)
    assert {d["reason"] for d in out if d["segment_id"] is not None and d["reason"] != "off_plan"} == {"no_battery_signal"}


def test_dbc_without_battery_signal_real_rav4(world, tmp_path):
    """The real comma2k19 RAV4 DBC has no HV-battery signals: the runtime says so and stays hybrid."""

    dbc = shared_path("data", "can", "toyota_new_mc_pt.dbc")
    toml = tmp_path / "rav4.toml"
    toml.write_text('[signals]\nspeed_kmh = "SPEED.SPEED"\n')
    from pipeline.car.loop import run
    from pipeline.car.session import open_session

    s = open_session(world["export"], "-", gps_lines=io.StringIO(world["day"].read_text()),
                     can_lines=io.StringIO(""), dbc=dbc, signals=toml, budget_kwh=BUDGET,
                     public_key=world["public_key"])
    out = []
    run(s.runtime, s.fixes, s.readings, lambda line: out.append(json.loads(line)))
    assert "hv_current_a" in s.runtime.energy_missing
    assert out and all(d["mode"] == "hybrid" for d in out)
    assert "no_battery_signal" in {d["reason"] for d in out}


def test_nmea_on_stdin_and_decisions_to_a_unix_socket(world, tmp_path):
    """The same trip as NMEA sentences on stdin (a live stream: arrival order, wall clock) with a plain
    energy feed; decisions to a unix socket the test listens on."""
    from pipeline.car.streams import nmea_lines

    rows = _rows(world)[:120]
    nmea = "".join(nmea_lines((pd.Timestamp(r["t"]).timestamp(), float(r["lat"]), float(r["lon"]),
                               float(r["speed_kmh"]) / 3.6) for r in rows))
    path = tmp_path / "decisions.sock"
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    srv.bind(str(path))
    srv.listen(1)
    got = bytearray()

    def serve():
        conn, _ = srv.accept()
        with conn:
            while chunk := conn.recv(65536):
                got.extend(chunk)

    th = threading.Thread(target=serve, daemon=True)
    th.start()
    energy = tmp_path / "energy.csv"
    energy.write_text("t,energy_used_kwh\n" + "".join(f"{pd.Timestamp(r['t']).timestamp()},{i * 0.0005}\n"
                                                      for i, r in enumerate(rows)))
    import subprocess
    import sys

    cp = subprocess.run([sys.executable, "-m", "cli.main", "vehicle", "run", str(world["export"]),
                         "--public-key", str(world["public_key"]), "--gps", "-",
                         "--energy", str(energy), "--budget-kwh", "0.22", "--out", f"unix:{path}"],
                        input=nmea, capture_output=True, text=True, cwd=REPO, timeout=120)
    th.join(10)
    srv.close()
    assert cp.returncode == 0, cp.stderr
    dec = [json.loads(x) for x in got.decode().splitlines()]
    assert len(dec) == len(rows)
    assert sum(d["segment_id"] is not None for d in dec) >= 0.9 * len(dec)
    assert all(KEYS <= set(d) for d in dec)


def test_output_refuses_a_non_loopback_address(world):
    cp = run_kerb("vehicle", "run", str(world["export"]), "--public-key", str(world["public_key"]),
                  "--gps", str(world["day"]), "--out", "tcp:192.0.2.1:9")
    assert cp.returncode != 0 and "loopback" in cp.stderr and "Traceback" not in cp.stderr


def test_export_carries_the_geometry_of_the_plan(world):
    """h-13a's trie policy export with the #18 geometry section: every driven segment and its successors."""
    from pipeline.car.geometry import decode
    from pipeline.db import connect
    from pipeline.vehicle import VehicleSchedule

    sched = VehicleSchedule.load(world["export"])
    assert sched.kind == "trie_policy"
    geo = decode(sched.sections["geometry"], sched.segments)
    driven = set(world["truth"]["segment_id"])
    assert driven <= set(geo.ids)
    con = connect(world["db"], read_only=True)
    try:
        succ = {b for a, b in con.execute("SELECT segment_id, next_segment_id FROM segment_successors").fetchall()
                if a in driven}
    finally:
        con.close()
    assert succ <= set(geo.ids)
    assert world["export_info"]["geometry_bytes"] == len(sched.sections["geometry"]) > 0


def test_runtime_path_imports_nothing_heavy(world, tmp_path):
    """What runs on the car (CAN or OBD battery source): no DuckDB, pandas, numpy, shapely or pyproj."""
    import subprocess
    import sys

    (tmp_path / "pids.csv").write_text(OBD_PIDS)
    (tmp_path / "obd.csv").write_text("\n".join(obd_poll_lines([(1767614276.0 + k, 5.0, 200.0) for k in range(9)])))

    code = f"""
import io, json, sys
from pipeline.car.loop import run
from pipeline.car.session import open_session
s = open_session({str(world["export"])!r}, {str(world["day"])!r}, public_key={str(world["public_key"])!r},
                 can={str(world["can"])!r}, dbc={str(world["sim"] / "kerb_phev.dbc")!r},
                 signals={str(world["sim"] / "kerb_phev_signals.toml")!r})
out = []
run(s.runtime, s.fixes, s.readings, out.append)
from pipeline.car.obd import ObdEnergy
assert len(list(ObdEnergy({str(tmp_path / "pids.csv")!r}).readings(open({str(tmp_path / "obd.csv")!r})))) == 9
print(len(out), sorted(m for m in ("numpy", "pandas", "duckdb", "shapely", "pyproj") if m in sys.modules))
"""
    cp = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert cp.returncode == 0, cp.stderr
    n, mods = cp.stdout.split(" ", 1)
    assert int(n) >= len(_rows(world)) and mods.strip() == "[]"


def test_lookahead_peeks_without_moving_the_trip_cursor(world):
    """``Trip.peek`` answers what ``enter`` will, leaving the cursor where it is; the runtime's
    policy keeps one cursor through decide -> look-ahead -> decide (no walk of the prefix again),
    and its answers equal the whole-prefix decision also when the prefix is taken back or restarts."""
    from pipeline.car.policy import load_policy
    from pipeline.vehicle import VehicleSchedule

    sched = VehicleSchedule.load(world["export"])
    assert sched.kind == "trie_policy"
    geo = load_policy(world["export"]).geometry
    truth = world["truth"].sort_values(["trip_id", "seq"])
    drive = [s for s in truth[truth["trip_id"] == truth["trip_id"].iloc[0]]["segment_id"]]
    drive = [s for k, s in enumerate(drive) if k == 0 or drive[k - 1] != s]
    trip, seen, peeked = sched.trip(), [], 0
    for k, seg in enumerate(drive):
        seen.append(seg)
        E = BUDGET - 0.003 * k
        assert trip.enter(seg, E, 8) == sched.decision(seg, E, 8, seen)
        node = trip._node
        for nxt in geo.succ[geo.index[seg]] if seg in geo.index else ():
            nid = geo.ids[nxt]
            assert trip.peek(nid, E, 8) == sched.decision(nid, E, 8, seen + [nid])
            peeked += 1
        assert trip._node == node and trip.prefix == seen
    assert peeked > len(drive)

    pol = load_policy(world["export"])
    cursor = None
    for k in range(1, len(drive) + 1):
        pre = drive[:k]
        assert pol.decide(pre[-1], 0.1, 8, pre) == sched.decision(pre[-1], 0.1, 8, pre).x
        cursor = cursor or pol._trip
        if k < len(drive):
            assert pol.peek(drive[k], 0.1, 8, pre) == sched.decision(drive[k], 0.1, 8, drive[:k + 1]).x
        assert pol._trip is cursor  # moved forward, never rebuilt
    for pre in (drive[:3] + drive[5:6], drive[4:6], drive[4:6] + [drive[0]]):  # taken back, a new trip
        assert pol.decide(pre[-1], 0.1, 8, pre) == sched.decision(pre[-1], 0.1, 8, pre).x


def test_obd_polls_as_the_battery_source(world, tmp_path):
    """``--obd LOG --pids TABLE``: the day's pack current and voltage, polled at 2 Hz over OBD-II
    (Prius Gen III PIDs) instead of the 10 Hz CAN broadcast, give the same trip energy and the
    same modes as the CAN run, through the CLI."""
    import cantools

    db = cantools.database.load_file(str(world["sim"] / "kerb_phev.dbc"))
    bat = db.get_message_by_name("BATTERY")
    samples = []
    for line in world["can"].read_text().splitlines():
        ts, _, frame = line.split(" ")
        fid, data = frame.split("#")
        if int(fid, 16) == bat.frame_id:
            v = bat.decode(bytes.fromhex(data))
            samples.append((float(ts.strip("()")), float(v["CURRENT"]), float(v["VOLTAGE"])))
    log, pids = tmp_path / "obd.csv", tmp_path / "pids.csv"
    log.write_text("\n".join(obd_poll_lines(samples[::5])) + "\n")
    pids.write_text(OBD_PIDS)
    cp = run_kerb("vehicle", "run", str(world["export"]), "--public-key", str(world["public_key"]),
                  "--gps", str(world["day"]), "--obd", str(log), "--pids", str(pids), "--budget-kwh", str(BUDGET))
    assert cp.returncode == 0, cp.stderr
    by_obd = [json.loads(line) for line in cp.stdout.splitlines()]
    by_can, _ = _run(world)
    assert len(by_obd) == len(by_can) and sum(d["mode"] == "ev" for d in by_obd) > 10
    assert not {d["reason"] for d in by_obd} & {"no_energy", "no_battery_signal"}
    left = [(a["energy_left_kwh"], b["energy_left_kwh"]) for a, b in zip(by_obd, by_can)
            if a["energy_left_kwh"] is not None and b["energy_left_kwh"] is not None]
    assert len(left) > 0.9 * len(by_can) and max(abs(a - b) for a, b in left) < 0.02 * BUDGET
    same = sum(a["mode"] == b["mode"] for a, b in zip(by_obd, by_can)) / len(by_can)
    assert same >= 0.97, same
    bad = run_kerb("vehicle", "run", str(world["export"]), "--public-key", str(world["public_key"]),
                   "--gps", str(world["day"]), "--obd", str(log))
    assert bad.returncode != 0 and "--obd needs --pids" in bad.stderr.splitlines()[-1]


def test_trip_budget_comes_from_the_export_header(world, tmp_path):
    """``kerb export --budget-kwh`` writes the trip budget into the signed header; the runtime uses
    it, ``--budget-kwh`` of the runtime overrides it, and a bad budget is one error line."""
    from pipeline.car.policy import load_policy

    key = world["public_key"].parent / "kerb-signing.key"
    out = tmp_path / "b.kerb"
    cp = run_kerb("export", "--vehicle", "car1", "--out", str(out), "--problem", "expected", "--key", str(key),
                  "--budget-kwh", "0.05", db=world["db"])
    assert cp.returncode == 0, cp.stderr
    pol = load_policy(out, world["public_key"])
    assert pol.header["budget_kwh"] == 0.05 and pol.budget_kwh == 0.05
    assert load_policy(out, world["public_key"], budget_kwh=0.1).budget_kwh == 0.1
    got, _ = _run(world, export=out, budget_kwh=None)
    left = [d["energy_left_kwh"] for d in got if d["energy_left_kwh"] is not None]
    assert left and max(left) == pytest.approx(0.05, abs=1e-6)
    assert all(d["energy_left_kwh"] > 0 for d in got if d["mode"] == "ev")
    got, _ = _run(world, export=out, budget_kwh=0.3)
    assert max(d["energy_left_kwh"] for d in got if d["energy_left_kwh"] is not None) == pytest.approx(0.3, abs=1e-6)
    bad = run_kerb("export", "--vehicle", "car1", "--out", str(tmp_path / "c.kerb"), "--problem", "expected",
                   "--budget-kwh", "-1", db=world["db"])
    assert bad.returncode != 0 and "--budget-kwh" in bad.stderr.splitlines()[-1] and not (tmp_path / "c.kerb").exists()


def test_standing_on_an_electric_stretch_is_petrol(world):
    """The export's execution rule: below ``ev_min_speed_ms`` the car is never electric."""
    from pipeline.vehicle import EV_MIN_SPEED_MS

    out, s = _run(world)
    assert s.runtime.policy.ev_min_speed_ms == EV_MIN_SPEED_MS > 0
    on_fix = [r for r in out if r["reason"] != "stale_gps"]
    speed = [float(r["speed_kmh"]) / 3.6 for r in _rows(world)]
    assert len(on_fix) == len(speed)
    ev = [v for r, v in zip(on_fix, speed) if r["mode"] == "ev"]
    standing = [v for r, v in zip(on_fix, speed) if r["reason"] == "standing"]
    assert ev and min(ev) >= EV_MIN_SPEED_MS
    assert standing and max(standing) < EV_MIN_SPEED_MS
