"""CAN ingest: every log format on a generated bus, decoding counts, quarantine, the real RAV4 log."""

from __future__ import annotations

import gzip
import json

import numpy as np
import pytest

from pipeline.db import connect
from pipeline.errors import KerbError
from pipeline.ingest.can.stage import ingest_can
from pipeline.ingest.gps.stage import ingest_gps
from tests.ingest_fixtures import T0, can_messages, drive, write_can_log, write_candump, write_csv
from tests.support import run_kerb, shared_path


@pytest.mark.parametrize("suffix", [".log", ".log.gz", ".asc", ".blf", ".trc"])
def test_formats_decode_and_grid(con, tmp_path, bus, suffix):
    dbc, smap, db = bus
    msgs = can_messages(db, n_s=30)
    f = tmp_path / f"bus{suffix}"
    (write_candump if suffix.startswith(".log") else write_can_log)(f, msgs)
    out = ingest_can(con, [f], vehicle="car", dbc=dbc, signals=smap)
    assert out["frames_read"] == len(msgs) == 630
    assert (out["frames_decoded"], out["frames_unknown"], out["rows_bad"]) == (600, 30, 0)
    rows = con.execute("SELECT epoch(t), speed_kmh, hv_voltage_v, hv_current_a, hv_power_kw, soc_pct, "
                       "engine_running, ev_mode FROM can_signals ORDER BY t").fetchall()
    assert len(rows) == 30 and out["signal_rows"] == 30
    ts = [r[0] for r in rows]
    assert ts == [T0 + i for i in range(30)]                     # whole seconds of the log's clock
    for t, speed, v, i, p, soc, eng, ev in rows:
        assert speed == pytest.approx(min(60, (t - T0) * 2), abs=0.02)
        assert v == pytest.approx(350.0) and soc == pytest.approx(60.0)
        assert p == pytest.approx(v * i / 1000, abs=1e-9)
        assert eng is True and ev is False


def test_ev_mode_ignition_trips_and_decode_failures(con, tmp_path, bus):
    dbc, smap, db = bus
    msgs = can_messages(db, n_s=60, engine_off_between=(20, 40), ignition_off_after=50)
    extra = ["(1714557700.000000) can0 200#0102",             # BATTERY with 2 bytes: fails to decode
             "(1714557700.100000) can0 200#0304",
             "this is not a frame"]
    f = write_candump(tmp_path / "b.log", msgs, extra)
    t, lat, lon, _ = drive(50)
    t2, la2, lo2, _ = drive(30, t0=T0 + 70)   # 20 s later (no time gap), but the ignition went off at 50 s
    g = write_csv(tmp_path / "g.csv", np.r_[t, t2], np.r_[lat, la2], np.r_[lon, lo2])
    ingest_gps(con, [g], vehicle="car")
    assert con.execute("SELECT count(*) FROM trips").fetchone()[0] == 1
    out = ingest_can(con, [f], vehicle="car", dbc=dbc, signals=smap)
    assert out["rows_bad"] == 3 and out["frames_failed"] == 2
    q = con.execute("SELECT row_number, reason, raw FROM quarantine ORDER BY reason").fetchall()
    assert len(q) == 2  # the two failures of one id are one row, with their count
    assert q[0][1].startswith("2 frame(s) of id 0x200 (BATTERY) failed to decode") and q[0][2].endswith("200#0102")
    assert q[1][1] == "not a candump frame line" and q[1][2] == "this is not a frame"
    ev = dict(con.execute("SELECT epoch(t) - ?, ev_mode FROM can_signals", [T0]).fetchall())
    assert ev[25] is True and ev[10] is False and ev[45] is False
    trips = con.execute("SELECT n_points, split_reason FROM trips ORDER BY t_start").fetchall()
    assert trips == [(50, "start"), (30, "ignition off")]
    assert con.execute("SELECT count(DISTINCT trip_id) FROM can_signals WHERE trip_id IS NOT NULL").fetchone()[0] == 1


def test_bad_inputs_are_one_line_errors(con, tmp_path, bus):
    dbc, smap, db = bus
    f = write_candump(tmp_path / "c.log", can_messages(db, n_s=2))
    bad_map = tmp_path / "bad.toml"
    bad_map.write_text('[signals]\nspeed_kmh = "VEHICLE.SPEEED"\n')
    with pytest.raises(KerbError, match="no signal 'SPEEED'"):
        ingest_can(con, [f], vehicle="car", dbc=dbc, signals=bad_map)
    bad_map.write_text('[signals]\nwarp_factor = "VEHICLE.SPEED"\n')
    with pytest.raises(KerbError, match="unknown quantity"):
        ingest_can(con, [f], vehicle="car", dbc=dbc, signals=bad_map)
    junk = tmp_path / "j.dbc"
    junk.write_text("BO_ what is this\n")
    with pytest.raises(KerbError, match="j.dbc"):
        ingest_can(con, [f], vehicle="car", dbc=junk)
    with pytest.raises(KerbError, match="unknown CAN log format"):
        ingest_can(con, [tmp_path / "bad.toml"], vehicle="car", dbc=dbc, signals=smap)
    trunc = tmp_path / "t.blf"
    write_can_log(trunc, can_messages(db, n_s=5))
    data = trunc.read_bytes()
    trunc.write_bytes(data[: len(data) // 2])
    out = ingest_can(con, [trunc], vehicle="car", dbc=dbc, signals=smap)  # keeps what it could read
    assert 0 < out["frames_read"] < 105 and out["rows_bad"] == 1
    assert con.execute("SELECT reason FROM quarantine WHERE source_path LIKE '%t.blf'").fetchone()[0].startswith(
        "BLF truncated: header announces 105 objects")


def test_rav4_real_log(tmp_path, tmp_db):
    log = shared_path("data", "can", "comma2k19_rav4_2018-08-02_seg40.candump.log.gz")
    dbc = shared_path("data", "can", "toyota_new_mc_pt.dbc")
    gnss = shared_path("data", "can", "comma2k19_rav4_2018-08-02_seg40.gnss.csv")
    smap = tmp_path / "rav4.toml"
    smap.write_text('[signals]\nspeed_kmh = "SPEED.SPEED"\nengine_running = "ENGINE_RPM.ENGINE_RUNNING"\n'
                    'rpm = "ENGINE_RPM.RPM"\n')
    cp = run_kerb("--json", "ingest", "can", str(log), "--vehicle", "rav4", "--dbc", str(dbc), "--signals", str(smap),
                  db=tmp_db, check=True)
    out = json.loads(cp.stdout)
    with gzip.open(log, "rt") as f:
        n_lines = sum(1 for line in f if line.strip())
    assert out["frames_read"] == n_lines == 98_800
    assert out["frames_decoded"] + out["frames_unknown"] + out["frames_failed"] == out["frames_read"]
    assert out["frames_decoded"] > 40_000 and out["rows_bad"] == 0
    con = connect(tmp_db)
    ingest_gps(con, [gnss], vehicle="rav4")
    # GNSS speed interpolated at each whole second vs the decoded SPEED on the grid.
    g = np.loadtxt(gnss, delimiter=",", skiprows=1)
    c = np.array(con.execute("SELECT epoch(t), speed_kmh, rpm, engine_running FROM can_signals ORDER BY t").fetchall(),
                 dtype=float)
    gnss_kmh = np.interp(c[:, 0], g[:, 0], g[:, 3] * 3.6)
    inside = (c[:, 0] >= g[0, 0]) & (c[:, 0] <= g[-1, 0])
    med = float(np.median(np.abs(c[inside, 1] - gnss_kmh[inside])))
    print(f"\nRAV4: frames read {out['frames_read']}, decoded {out['frames_decoded']}, unknown {out['frames_unknown']}; "
          f"grid rows {len(c)}; median |SPEED - GNSS| = {med:.3f} km/h over {inside.sum()} s; "
          f"RPM {np.nanmin(c[:, 2]):.0f}..{np.nanmax(c[:, 2]):.0f}, engine running {np.nanmean(c[:, 3]):.0%} of seconds")
    assert inside.sum() >= 55 and med <= 1.0
    assert np.all(c[:, 3] == 1) and np.nanmin(c[:, 2]) > 500  # highway: engine on, RPM plausible
    assert con.execute("SELECT count(*) FROM can_signals WHERE trip_id IS NULL").fetchone()[0] == 0
    con.close()


def _table(con, sql):
    return sorted(con.execute(sql).fetchall(), key=repr)


@pytest.mark.parametrize("workers", [1, 2])
def test_batch_ingest_writes_what_file_by_file_writes(tmp_path, tmp_db, bus, workers):
    """The nightly's batch path: same rows as `kerb ingest can` file by file; a broken file is
    reported and left for the next run; a rerun adds nothing."""
    from pipeline.ingest.can.batch import ingest_can_batch

    dbc, smap, db = bus
    logs = []
    for k, (t0, n_s, extra) in enumerate([(T0, 40, ["junk line"]), (T0 + 30, 40, []),   # 10 s overlap
                                          (T0 + 4000, 20, ["(1714561700.0) can0 200#01"])]):
        logs.append(write_candump(tmp_path / f"d{k}.log", can_messages(db, n_s=n_s, t0=t0,
                                                                     ignition_off_after=n_s - 5), extra))
    broken = tmp_path / "broken.log.gz"
    broken.write_bytes(b"\x1f\x8bnot gzip at all")
    t, lat, lon, _ = drive(4100)
    gps = write_csv(tmp_path / "g.csv", t, lat, lon)
    cons = {}
    for mode in ("files", "batch"):
        c = connect(tmp_path / f"{mode}.duckdb")
        ingest_gps(c, [gps], vehicle="car")
        if mode == "files":
            for f in logs:
                ingest_can(c, [f], vehicle="car", dbc=dbc, signals=smap)
        else:
            out = ingest_can_batch(c, logs + [broken], "car", dbc, smap, workers=workers)
            assert out["files_ingested"] == 3 and len(out["errors"]) == 1 and "broken.log.gz" in out["errors"][0]
            assert out["signal_rows_overlapping"] == 10 and out["frames_failed"] == 1
            again = ingest_can_batch(c, logs, "car", dbc, smap)
            assert again["files_skipped_as_already_ingested"] == 3 and again["files_ingested"] == 0
        cons[mode] = c
    a, b = cons["files"], cons["batch"]
    for sql in ("SELECT * FROM can_signals",
                "SELECT source_path, row_number, reason, raw FROM quarantine",
                "SELECT sha256, path, kind, vehicle_id, rows_ok, rows_bad FROM ingested_files",
                "SELECT vehicle_id, trip_id, t_start, t_end, n_points, short FROM trips"):
        assert _table(a, sql) == _table(b, sql), sql
    assert b.execute("SELECT count(*) FROM trips").fetchone()[0] >= 2  # the ignition-off split happened
    assert b.execute("SELECT count(*) FROM ingested_files WHERE path LIKE '%broken%'").fetchone()[0] == 0
    a.close()
    b.close()
