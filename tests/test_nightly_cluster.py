"""The nightly's read-ahead (:mod:`pipeline.nightly.cluster_ingest`) on a real local Dask cluster.

GPS files and CAN logs are parsed / decoded on two worker processes ahead of the writer, in a
bounded window; the batch ingest fed with those futures writes the same rows as the serial
batch path.
"""

from __future__ import annotations

from types import SimpleNamespace

from pipeline.dask_pool import SharedCluster
from pipeline.db import connect
from pipeline.safeio import file_sha256
from tests.ingest_fixtures import T0, can_messages, drive, write_candump, write_csv


def _rows(con) -> dict:
    """Every ingest table's rows, without run ids (two databases number their runs alike, but
    that is not what is compared)."""
    out = {}
    for t in ("can_signals", "gps_points", "quarantine", "ingested_files", "trips"):
        cols = [c for (c,) in con.execute("SELECT column_name FROM information_schema.columns WHERE table_name = ? "
                                          "ORDER BY ordinal_position", [t]).fetchall() if c not in ("run_id", "ingested_at")]
        out[t] = sorted(con.execute(f"SELECT {', '.join(cols)} FROM {t}").fetchall(), key=repr)
    return out


def test_read_ahead_window_and_rows_equal_serial(tmp_path, bus, monkeypatch):  # noqa: F811
    from pipeline.ingest.can.batch import ingest_can_batch
    from pipeline.ingest.gps.batch import ingest_gps_batch
    from pipeline.nightly import cluster_ingest

    dbc, smap, db = bus
    logs = [write_candump(tmp_path / f"d{k}.log", can_messages(db, n_s=40, t0=T0 + 100 * k, ignition_off_after=35))
            for k in range(3)]
    gps = []
    for k in range(3):
        t, lat, lon, sp = drive(120, t0=T0 + 100 * k)
        gps.append(write_csv(tmp_path / f"g{k}.csv", t, lat, lon, sp))
    v = SimpleNamespace(vehicle_id="car", dbc=dbc, signals=smap)
    todo = [(v, "gps", [(p, file_sha256(p)) for p in gps]), (v, "can", [(p, file_sha256(p)) for p in logs])]
    shas = {str(p): sha for _, _, new in todo for p, sha in new}

    monkeypatch.setattr(cluster_ingest, "PARSE_AHEAD_FILES", 4)
    cluster = SharedCluster(2, None)
    cluster.start()
    try:
        ahead = cluster_ingest.Ahead(cluster, todo)
        assert len(ahead.futures) == 4  # the window: 3 GPS files and the first CAN log
        con = connect(tmp_path / "ahead.duckdb")
        got = ahead.take("gps", todo[0][2])
        assert len(got) == 3 and len(ahead.futures) == 3  # topped up with the other two logs
        g = ingest_gps_batch(con, gps, vehicle="car", parsed=got, shas=shas)
        c = ingest_can_batch(con, logs, "car", dbc, smap, decoded=ahead.take("can", todo[1][2]), shas=shas)
        assert not ahead.futures and g["files_ingested"] == 3 and c["files_ingested"] == 3 and not c["errors"]
        ahead_rows = _rows(con)
        con.close()
    finally:
        cluster.close()
    con = connect(tmp_path / "serial.duckdb")
    ingest_gps_batch(con, gps, vehicle="car")
    ingest_can_batch(con, logs, "car", dbc, smap)
    serial_rows = _rows(con)
    con.close()
    assert serial_rows == ahead_rows
    assert serial_rows["can_signals"] and serial_rows["gps_points"] and len(serial_rows["ingested_files"]) == 6


def test_no_cluster_submits_nothing():
    from pipeline.nightly.cluster_ingest import Ahead

    v = SimpleNamespace(vehicle_id="car", dbc="x.dbc", signals=None)
    ahead = Ahead(SharedCluster(1, None), [(v, "gps", [("a.csv", "0" * 64)])])
    assert ahead.futures == {} and ahead.take("gps", [("a.csv", "0" * 64)]) == {}
