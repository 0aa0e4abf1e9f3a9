"""GPS ingest: every reader, the validation rules, trips, idempotency, the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.db import connect
from pipeline.errors import KerbError
from pipeline.ingest.gps.stage import ingest_gps
from tests.ingest_fixtures import T0, drive, iso, write_csv, write_fcd, write_gpx, write_parquet, write_ved
from tests.support import REPO, run_kerb

TABLES = ("ingested_files", "quarantine", "gps_points", "can_signals", "trips", "obd_values")


def snapshot(con) -> dict:
    """Every ingest table's full contents (sorted), to compare before/after."""
    return {t: con.execute(f"SELECT * FROM {t} ORDER BY ALL").fetchall() for t in TABLES}


def reasons(con):
    return [r[0] for r in con.execute("SELECT reason FROM quarantine ORDER BY row_number").fetchall()]


@pytest.mark.parametrize("style", ["iso", "s", "ms"])
def test_csv_time_styles_and_speed(con, tmp_path, style):
    t, lat, lon, sp = drive(30)
    f = write_csv(tmp_path / "a.csv", t, lat, lon, sp, time_style=style)
    out = ingest_gps(con, [f], vehicle="car")
    assert (out["rows_ok"], out["rows_bad"]) == (30, 0)
    first, speed = con.execute("SELECT min(t), avg(speed_kmh) FROM gps_points").fetchone()
    assert abs(first.timestamp() - T0) < 1e-3
    assert speed == pytest.approx(36.0)  # plain 'speed' is m/s


def test_csv_column_names_and_mapping(con, tmp_path):
    t, lat, lon, sp = drive(5)
    f = write_csv(tmp_path / "b.csv", t, lat, lon, sp, names=("Timestamp", "Latitude", "Lng", "speed_kmh"))
    assert ingest_gps(con, [f], vehicle="car")["rows_ok"] == 5
    g = write_csv(tmp_path / "c.csv", t + 100, lat, lon, names=("when", "north", "east"))
    with pytest.raises(KerbError, match="no time/lat/lon column"):
        ingest_gps(con, [g], vehicle="car")
    assert ingest_gps(con, [g], vehicle="car", columns={"time": "when", "lat": "north", "lon": "east"})["rows_ok"] == 5


def test_validation_rules_each_reason(con, tmp_path):
    t, lat, lon, _ = drive(8)
    rows = ["time,lat,lon"]
    rows += [f"{iso(t[0])},{lat[0]},{lon[0]}", f"{iso(t[1])},{lat[1]},{lon[1]}"]
    rows += [f"{iso(t[2])},{lat[2] + 0.5},{lon[2]}"]                 # lone outlier (55 km in 1 s)
    rows += [f"{iso(t[3])},{lat[3]},{lon[3]}"]                       # good again: compared with row 3
    rows += [f"{iso(t[3])},{lat[3]},{lon[3]}"]                       # duplicate
    rows += [f"{iso(t[1])},{lat[1]},{lon[1]}"]                       # backwards
    rows += ["yesterday,60.1,24.9", f"{iso(t[4])},nan,{lon[4]}", f"{iso(t[5])},{lat[5]},200",
             f"{iso(t[6])},0,0", f"{iso(t[7])},{lat[7]}", f"{iso(t[7])},{lat[7]},{lon[7]}"]
    f = tmp_path / "v.csv"
    f.write_text("\n".join(rows) + "\n")
    out = ingest_gps(con, [f], vehicle="car")
    assert out["rows_ok"] + out["rows_bad"] == len(rows) - 1
    got = dict(con.execute("SELECT row_number, reason FROM quarantine").fetchall())
    assert set(got) == {4, 6, 7, 8, 9, 10, 11, 12}
    assert got[4].startswith("impossible jump from row 3")
    assert got[6].startswith("duplicate fix") and got[7].startswith("time goes backwards")
    assert "unparseable time" in got[8] and "not a number" in got[9] and "out of range" in got[10]
    assert "both 0" in got[11] and "expected 3 fields" in got[12]
    kept = [r[0] for r in con.execute("SELECT row_number FROM gps_points ORDER BY t").fetchall()]
    assert kept == [2, 3, 5, 13]  # the outlier's neighbours stay
    raw = con.execute("SELECT raw FROM quarantine WHERE row_number = 8").fetchone()[0]
    assert raw == "yesterday,60.1,24.9"


def test_outlier_at_start_reanchors(con, tmp_path):
    t, lat, lon, _ = drive(10)
    lat = lat.copy()
    lat[0] += 1.0  # first fix 111 km off: the stream re-anchors on the consistent ones after it
    f = write_csv(tmp_path / "s.csv", t, lat, lon)
    out = ingest_gps(con, [f], vehicle="car")
    assert out["rows_ok"] + out["rows_bad"] == 10
    assert out["rows_ok"] >= 8  # at most the re-anchoring run is lost, never the whole stream


def test_chunk_boundaries_keep_state(con, tmp_path, monkeypatch):
    import pipeline.ingest.gps.read as gps

    t, lat, lon, _ = drive(50)
    lat = lat.copy()
    lat[20] += 0.5
    f = write_csv(tmp_path / "k.csv", t, lat, lon)
    real = gps.read_csv
    monkeypatch.setattr(gps, "read_csv", lambda s, c=None, n=0: real(s, c, 7))  # chunks of 7 rows
    out = ingest_gps(con, [f], vehicle="car")
    assert (out["rows_ok"], out["rows_bad"]) == (49, 1)
    assert con.execute("SELECT row_number FROM quarantine").fetchone()[0] == 22


def test_gpx_parquet_fcd(con, tmp_path):
    t, lat, lon, sp = drive(20)
    assert ingest_gps(con, [write_gpx(tmp_path / "a.gpx", t, lat, lon)], vehicle="g")["rows_ok"] == 20
    assert ingest_gps(con, [write_parquet(tmp_path / "a.parquet", t, lat, lon, sp)], vehicle="p")["rows_ok"] == 20
    assert con.execute("SELECT avg(speed_kmh) FROM gps_points WHERE vehicle_id = 'p'").fetchone()[0] == pytest.approx(36)
    _, la2, lo2, sp2 = drive(10, lat0=60.2)
    fcd = write_fcd(tmp_path / "a.fcd.xml", {"veh0": (lat, lon, sp), "veh1": (la2, lo2, sp2)})
    out = ingest_gps(con, [fcd], t0="2024-05-01T10:00:00Z")
    assert out["rows_ok"] == 30 and out["vehicles"] == ["veh0", "veh1"]
    first = con.execute("SELECT min(t) FROM gps_points WHERE vehicle_id = 'veh0'").fetchone()[0]
    assert abs(first.timestamp() - T0) < 1e-6
    metres = tmp_path / "m.xml"
    metres.write_text('<fcd-export><timestep time="0"><vehicle id="a" x="100" y="200" speed="1"/></timestep></fcd-export>')
    with pytest.raises(KerbError, match="not geographic"):
        ingest_gps(con, [metres])


def test_ved_layout(con, tmp_path):
    f = write_ved(tmp_path / "ved.csv", [("8", "706", 1.5, 40), ("8", "707", 1.75, 30), ("10", "1", 3.25, 20)])
    out = ingest_gps(con, [f])  # no --vehicle: the file names them
    assert out["vehicles"] == ["10", "8"] and out["rows_ok"] == 90
    t0 = con.execute("SELECT min(t) FROM gps_points WHERE source_trip = '706'").fetchone()[0]
    assert t0.isoformat().startswith("2017-11-02T12:00:00")  # 2017-11-01 + 1.5 days
    trips = con.execute("SELECT vehicle_id, n_points FROM trips ORDER BY vehicle_id, t_start").fetchall()
    assert trips == [("10", 20), ("8", 40), ("8", 30)]
    sig = con.execute("SELECT count(*), count(rpm), avg(hv_voltage_v), count(engine_running), count(ev_mode) "
                      "FROM can_signals WHERE vehicle_id = '8'").fetchone()
    assert sig[0] >= 68 and 0 < sig[1] < sig[0]   # empty RPM cells stay NULL (not 0)
    assert 349 < sig[2] < 355
    assert con.execute("SELECT count(*) FROM can_signals WHERE hv_power_kw IS NOT NULL").fetchone()[0] > 0
    assert con.execute("SELECT count(*) FROM can_signals WHERE trip_id IS NULL").fetchone()[0] == 0


def test_trips_gap_short_and_resplit(con, tmp_path):
    t1, la1, lo1, _ = drive(120)
    t2, la2, lo2, _ = drive(5, t0=T0 + 3600)  # an hour later, 5 fixes: short trip
    a = write_csv(tmp_path / "a.csv", np.r_[t1, t2], np.r_[la1, la2], np.r_[lo1, lo2])
    ingest_gps(con, [a], vehicle="car")
    trips = con.execute("SELECT trip_id, n_points, short FROM trips ORDER BY t_start").fetchall()
    assert trips == [("car-20240501T100000", 120, False), ("car-20240501T110000", 5, True)]
    assert con.execute("SELECT count(*) FROM gps_points WHERE trip_id IS NULL").fetchone()[0] == 0
    con.execute("UPDATE trips SET matched = TRUE")
    # A later file fills the second trip and adds a third: the first trip keeps 'matched'.
    t3, la3, lo3, _ = drive(60, t0=T0 + 3605, lat0=float(la2[-1]), lon0=float(lo2[-1]))
    t4, la4, lo4, _ = drive(30, t0=T0 + 7200)
    b = write_csv(tmp_path / "b.csv", np.r_[t3, t4], np.r_[la3, la4], np.r_[lo3, lo4])
    out = ingest_gps(con, [b], vehicle="car")
    trips = con.execute("SELECT trip_id, n_points, short, matched FROM trips ORDER BY t_start").fetchall()
    assert trips == [("car-20240501T100000", 120, False, True), ("car-20240501T110000", 65, False, False),
                     ("car-20240501T120000", 30, True, False)]
    assert out["trips"] == {"trips": 3, "short": 1, "unmatched": 2}


def test_idempotent_and_cli(tmp_path, tmp_db):
    t, lat, lon, sp = drive(40)
    a = write_csv(tmp_path / "a.csv", t, lat, lon, sp)
    g = write_gpx(tmp_path / "b.gpx", t + 1000, lat, lon)
    v = write_ved(tmp_path / "v.csv", [("3", "9", 2.0, 15)])
    cp = run_kerb("--json", "ingest", "gps", str(a), str(g), "--vehicle", "car", db=tmp_db, check=True)
    first = json.loads(cp.stdout)
    assert first["files"] == 2 and first["rows_ok"] == 80 and first["files_skipped_as_already_ingested"] == 0
    import cantools

    from pipeline.ingest.can.stage import ingest_can
    from pipeline.ingest.obd.stage import ingest_obd
    from tests.ingest_fixtures import TEST_DBC, TEST_MAP, can_messages, write_candump

    dbc, smap = tmp_path / "t.dbc", tmp_path / "m.toml"
    dbc.write_text(TEST_DBC)
    smap.write_text(TEST_MAP)
    log = write_candump(tmp_path / "bus.log", can_messages(cantools.database.load_string(TEST_DBC), n_s=20))
    obd = tmp_path / "obd.csv"
    obd.write_text("time,header,pid,data\n" + "".join(f"{iso(T0 + 100 + s)},7E0,010D,{s:02X}\n" for s in range(20)))
    with connect(tmp_db) as c:
        ingest_gps(c, [v])
        ingest_can(c, [log], vehicle="car", dbc=dbc, signals=smap)
        ingest_obd(c, [obd], vehicle="car")
        before = snapshot(c)
        assert all(before[t] for t in TABLES if t != "quarantine")
        again = ingest_gps(c, [a, g, v], vehicle="car")
        assert again["files_skipped_as_already_ingested"] == 3 and again["rows_ok"] == 0
        assert ingest_can(c, [log], vehicle="car", dbc=dbc, signals=smap)["files_skipped_as_already_ingested"] == 1
        assert ingest_obd(c, [obd], vehicle="car")["files_skipped_as_already_ingested"] == 1
        assert snapshot(c) == before
    bad = tmp_path / "x.csv"
    bad.write_text("foo,bar\n1,2\n")
    cp = run_kerb("ingest", "gps", str(bad), "--vehicle", "car", db=tmp_db)
    assert cp.returncode == 2 and cp.stderr.count("\n") == 1 and "no time/lat/lon column" in cp.stderr
    assert "Traceback" not in cp.stderr


def test_file_is_one_transaction(con, tmp_path, monkeypatch):
    """A failure half way through a file leaves none of its rows and no ingested_files row."""
    import pipeline.ingest.gps.stage as gl

    t, lat, lon, _ = drive(30)
    f = write_csv(tmp_path / "a.csv", t, lat, lon)
    real = gl.resplit_trips

    def boom(*a, **k):
        raise KerbError("simulated crash after the rows were written")

    monkeypatch.setattr(gl, "resplit_trips", boom)
    with pytest.raises(KerbError):
        ingest_gps(con, [f], vehicle="car")
    assert con.execute("SELECT count(*) FROM gps_points").fetchone()[0] == 0
    assert con.execute("SELECT count(*) FROM ingested_files").fetchone()[0] == 0
    assert con.execute("SELECT status FROM runs").fetchone()[0] == "failed"
    monkeypatch.setattr(gl, "resplit_trips", real)
    assert ingest_gps(con, [f], vehicle="car")["rows_ok"] == 30


def test_kill_leaves_whole_files_or_nothing(tmp_path, tmp_db):
    """SIGKILL during an ingest: afterwards the file is either fully in or not at all, and a rerun completes it."""
    import os
    import signal
    import subprocess
    import sys
    import time

    t, lat, lon, sp = drive(80_000, dt=0.2, speed_mps=5.0)
    f = write_csv(tmp_path / "big.csv", t, lat, lon, sp, time_style="s")
    p = subprocess.Popen([sys.executable, "-m", "cli.main", "--db", str(tmp_db), "ingest", "gps", str(f),
                          "--vehicle", "car"], cwd=REPO, env=dict(os.environ, KERB_PROGRESS="1"),
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    started = False
    for line in p.stderr:  # the stage announces the file once its transaction is open
        if "ingesting big.csv" in line:
            started = True
            break
    time.sleep(0.5)
    p.send_signal(signal.SIGKILL)
    p.wait()
    assert started
    with connect(tmp_db) as c:
        files = c.execute("SELECT count(*) FROM ingested_files").fetchone()[0]
        points = c.execute("SELECT count(*) FROM gps_points").fetchone()[0]
        assert (files, points) in ((0, 0), (1, 80_000))
        status = [r[0] for r in c.execute("SELECT status FROM runs").fetchall()]
        print(f"\nafter SIGKILL: {files} file(s), {points} points, runs {status}")
        ingest_gps(c, [f], vehicle="car")
        assert c.execute("SELECT count(*) FROM gps_points").fetchone()[0] == 80_000
        assert c.execute("SELECT count(*) FROM ingested_files").fetchone()[0] == 1


def test_duplicate_of_another_files_fix(con, tmp_path):
    t, lat, lon, _ = drive(20)
    ingest_gps(con, [write_csv(tmp_path / "a.csv", t, lat, lon)], vehicle="car")
    t2, la2, lo2, _ = drive(10, t0=T0 + 15, lat0=float(lat[15]), lon0=float(lon[15]))  # 5 fixes overlap in time
    out = ingest_gps(con, [write_csv(tmp_path / "b.csv", t2, la2, lo2)], vehicle="car")
    assert (out["rows_ok"], out["rows_bad"]) == (5, 5)
    q = con.execute("SELECT row_number, reason FROM quarantine ORDER BY row_number").fetchall()
    assert [r for r, _ in q] == [2, 3, 4, 5, 6] and all("already has a fix" in why for _, why in q)
    assert con.execute("SELECT count(*), count(DISTINCT t) FROM gps_points").fetchone() == (25, 25)
