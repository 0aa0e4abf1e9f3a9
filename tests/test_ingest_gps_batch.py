"""Batched GPS ingest (the nightly's path) writes the same rows as the per-file path."""

from __future__ import annotations

import numpy as np

from pipeline.db import connect
from pipeline.ingest.gps.batch import ingest_gps_batch
from pipeline.ingest.gps.stage import ingest_gps
from tests.ingest_fixtures import T0, drive, write_csv, write_ved

# Columns that name the run or the wall clock (one run per batch instead of one per file).
_QUERIES = {
    "gps_points": "SELECT * FROM gps_points ORDER BY ALL",
    "quarantine": "SELECT source_path, row_number, reason, raw, file_sha256 FROM quarantine ORDER BY ALL",
    "ingested_files": "SELECT sha256, path, kind, vehicle_id, rows_ok, rows_bad FROM ingested_files ORDER BY ALL",
    "trips": "SELECT vehicle_id, trip_id, t_start, t_end, n_points, short, matched FROM trips ORDER BY ALL",
    "can_signals": "SELECT * FROM can_signals ORDER BY ALL",
}


def _tables(db):
    con = connect(db, read_only=True)
    try:
        return {t: con.execute(q).fetchall() for t, q in _QUERIES.items()}
    finally:
        con.close()


def _files(tmp_path):
    """A day of one car in three files (overlapping in time, bad rows, a gap), plus a VED file."""
    t, lat, lon, sp = drive(400)
    lat = lat.copy()
    lat[50] += 0.5  # a jump
    a = write_csv(tmp_path / "a.csv", t[:200], lat[:200], lon[:200], sp[:200])
    # b overlaps a by 20 fixes (duplicates of another file's fixes) and repeats one of its own rows
    tb, lab, lob, spb = (np.r_[x[180:300], x[250:251]] for x in (t, lat, lon, sp))
    b = write_csv(tmp_path / "b.csv", tb, lab, lob, spb)
    # c starts after a 10-minute gap: a second trip
    t2, la2, lo2, sp2 = drive(150, t0=T0 + 400 + 600, lat0=float(lat[-1]), lon0=float(lon[-1]))
    c = write_csv(tmp_path / "c.csv", t2, la2, lo2, sp2)
    bad = tmp_path / "d.csv"
    bad.write_text("time,lat,lon\nnot-a-time,91,0\n2024-01-01T00:00:00Z,60.1,24.9\n")
    ved = write_ved(tmp_path / "v.csv", [("7", "1", 1.5, 80), ("7", "2", 1.5, 60)])
    return [a, b, c, bad], [ved]


def test_batch_writes_the_same_rows_as_file_by_file(tmp_path, workers=1):
    """Serial parsing here; tests/test_nightly_cluster.py runs it on a real Dask cluster."""
    csvs, veds = _files(tmp_path)
    serial, batch = tmp_path / "serial.duckdb", tmp_path / "batch.duckdb"
    con = connect(serial)
    ingest_gps(con, csvs, vehicle="car")
    ingest_gps(con, veds)
    con.close()
    con = connect(batch)
    out = ingest_gps_batch(con, csvs, vehicle="car", workers=workers)
    out_ved = ingest_gps_batch(con, veds, workers=workers)
    again = ingest_gps_batch(con, csvs + veds, vehicle="car", workers=workers)
    runs = con.execute("SELECT count(*) FROM runs WHERE stage = 'ingest.gps'").fetchone()[0]
    con.close()
    a, b = _tables(serial), _tables(batch)
    for t in _QUERIES:
        assert a[t] == b[t], t
    assert len(a["gps_points"]) > 500 and len(a["quarantine"]) >= 23 and len(a["trips"]) >= 3
    assert len(a["can_signals"]) > 0
    assert any("already has a fix" in r[2] for r in b["quarantine"])
    assert out["files_ingested"] == 4 and out["rows_ok"] + out_ved["rows_ok"] == len(b["gps_points"])
    assert out_ved["signal_rows"] > 0 and out["errors"] == []
    assert again["files_ingested"] == 0 and again["files_skipped_as_already_ingested"] == 5
    assert runs == 2  # one run per batch


def test_one_insert_for_many_files_equals_one_per_file(tmp_path):
    """``record_files`` / ``quarantine_files`` (one insert per batch) write the rows, in the
    order, that ``record_file`` / ``quarantine`` write file by file (a NULL vehicle, a file
    without quarantine rows, a NULL raw and row number included)."""
    from pipeline.ingest.files import quarantine, quarantine_files, record_file, record_files

    files = [("a" * 64, tmp_path / "a.csv", "gps", "car", 10, 2), ("b" * 64, tmp_path / "b.csv", "gps", None, 0, 1),
             ("c" * 64, tmp_path / "c.csv", "can", "car", 5, 0)]
    bad = [(tmp_path / "a.csv", [(3, "bad time", "x,1"), (None, "gap", None)], "a" * 64),
           (tmp_path / "c.csv", [], "c" * 64), (tmp_path / "b.csv", [(1, "bad lat", "91,0")], None)]
    got = {}
    for tag in ("each", "batch"):
        con = connect(tmp_path / f"{tag}.duckdb")
        if tag == "each":
            for f in files:
                record_file(con, *f, 7)
            n = sum(quarantine(con, p, rows, sha, 7) for p, rows, sha in bad)
        else:
            assert record_files(con, files, 7) == 3
            n = quarantine_files(con, bad, 7)
        assert n == 3
        got[tag] = [con.execute("SELECT sha256, path, kind, vehicle_id, rows_ok, rows_bad, run_id, "
                                "ingested_at IS NOT NULL FROM ingested_files").fetchall(),
                    con.execute("SELECT * FROM quarantine").fetchall()]  # insertion order
        con.close()
    assert got["each"] == got["batch"]
    assert got["batch"][0][1][3] is None and got["batch"][1][1][1] is None and len(got["batch"][1]) == 3
