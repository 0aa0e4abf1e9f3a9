"""Ingest under hostile files: a gzip bomb, a 10^6-column header, a line over the line cap,
a FIFO; SQL and numbers from the environment. Each is one error line for the file, or one
quarantine row for the line while the good rows go in (pipeline/ingest/textio.py caps)."""

from __future__ import annotations

import gzip
import os

import pytest

from tests.hostile import write_gzip_bomb, write_long_line, write_wide_header
from pipeline.errors import KerbError
from tests.ingest_fixtures import T0, TEST_DBC, TEST_MAP, can_messages, drive, write_candump, write_csv

# Small caps keep the tests fast; the bench runs the real ones (2 GB / 1 MB) on real sizes.
SMALL = {"max_decompressed_bytes": 8 << 20, "max_line_bytes": 64 << 10}


def _quarantine(con):
    return con.execute("SELECT row_number, reason, length(raw) FROM quarantine ORDER BY row_number").fetchall()


def test_gps_long_line_is_one_quarantine_row_and_bomb_is_one_error(con, tmp_path):
    from pipeline.ingest.gps.stage import ingest_gps
    from pipeline.ingest.textio import limits

    good = write_csv(tmp_path / "g.csv", *drive(50)).read_bytes()
    f = write_long_line(tmp_path / "long.csv", good, 200 << 10)
    with limits(**SMALL):
        out = ingest_gps(con, [f], vehicle="car")
    assert out["rows_ok"] == 50 and out["rows_bad"] == 1
    [(row, reason, n)] = _quarantine(con)
    assert row == 27 and "line longer than 65536 bytes" in reason and n < 100
    bomb = write_gzip_bomb(tmp_path / "bomb.csv.gz", 20 << 20, line=b"time,lat,lon\n")
    assert bomb.stat().st_size < 100 << 10
    with limits(**SMALL), pytest.raises(KerbError, match="more than 8388608 bytes after decompression"):
        ingest_gps(con, [bomb], vehicle="car")
    with pytest.raises(KerbError, match="header has 1000000 columns|header line longer"):
        ingest_gps(con, [write_wide_header(tmp_path / "wide.csv")], vehicle="car")


def test_obd_csv_reader_caps(con, tmp_path):
    from pipeline.ingest.obd.stage import ingest_obd
    from pipeline.ingest.textio import limits

    text = (f"timestamp,ecu,pid,response\n{T0},7E0,010C,41 0C 1A F8\n{T0 + 0.5},7E0,010D,41 0D 32\n").encode()
    f = write_long_line(tmp_path / "obd.csv", text, 100 << 10)
    with limits(**SMALL):
        out = ingest_obd(con, [f], vehicle="car")
    assert out["rows_ok"] == 2 and out["rows_bad"] == 1, out
    assert any("line longer than" in r for _, r, _ in _quarantine(con))
    wide = tmp_path / "wide.csv"
    wide.write_bytes(b",".join(b"c" for _ in range(5000)) + b"\n1\n")
    with pytest.raises(KerbError, match="unreadable header: 5000 fields"):
        ingest_obd(con, [wide], vehicle="car")
    with limits(**SMALL), pytest.raises(KerbError, match="after decompression"):
        ingest_obd(con, [write_gzip_bomb(tmp_path / "obd.csv.gz", 20 << 20, b"timestamp,ecu,pid,response\n")],
                   vehicle="car")


def test_candump_long_line_quarantined_both_paths(con, tmp_path):
    import cantools

    from pipeline.ingest.can import read as can_mod
    from pipeline.ingest.can.stage import ingest_can
    from pipeline.ingest.textio import limits

    dbc, smap = tmp_path / "t.dbc", tmp_path / "m.toml"
    dbc.write_text(TEST_DBC)
    smap.write_text(TEST_MAP)
    msgs = can_messages(cantools.database.load_file(str(dbc)), n_s=5)
    f = write_candump(tmp_path / "bus.log", msgs)
    f.write_bytes(f.read_bytes() + b"(1.0) can0 1" + b"0" * (100 << 10) + b"\n")
    with limits(**SMALL):
        out = ingest_can(con, [f], vehicle="car", dbc=dbc, signals=smap)
    assert out["frames_read"] == len(msgs) and out["rows_bad"] == 1
    assert "line longer than 65536 bytes" in _quarantine(con)[0][1]
    f2 = tmp_path / "bus2.log"
    f2.write_bytes(f.read_bytes() + b"\n")  # another sha; through the streaming (python-can) path
    old = can_mod.FAST_PATH_MAX_BYTES
    can_mod.FAST_PATH_MAX_BYTES = 10
    try:
        with limits(**SMALL):
            out2 = ingest_can(con, [f2], vehicle="car", dbc=dbc, signals=smap)
    finally:
        can_mod.FAST_PATH_MAX_BYTES = old
    assert (out2["frames_read"], out2["rows_bad"]) == (out["frames_read"], 1)
    bomb = tmp_path / "bomb.log.gz"
    write_gzip_bomb(bomb, 20 << 20)
    with limits(**SMALL), pytest.raises(KerbError, match="after decompression"):
        ingest_can(con, [bomb], vehicle="car", dbc=dbc, signals=smap)


def test_fifo_and_ids_refused(con, tmp_path):
    from pipeline.ingest.gps.stage import ingest_gps

    fifo = tmp_path / "in.csv"
    os.mkfifo(fifo)
    with pytest.raises(KerbError, match="not a regular file"):
        ingest_gps(con, [fifo], vehicle="car")
    good = write_csv(tmp_path / "g.csv", *drive(5))
    for vid, word in [("", "non-empty"), ("a\nb", "control character"), ("x" * 100_000, "characters long")]:
        with pytest.raises(KerbError, match=word):
            ingest_gps(con, [good], vehicle=vid)


def test_environment_values_never_reach_sql(con, tmp_db, tmp_path, monkeypatch, kerb):
    from pipeline.ingest.gps.stage import ingest_gps

    con.execute("CREATE TABLE canary (x INT)")
    good = write_csv(tmp_path / "g.csv", *drive(5))
    monkeypatch.setenv("KERB_INGEST_MEMORY_LIMIT", "1GB'; DROP TABLE canary; SELECT '")
    with pytest.raises(KerbError, match="KERB_INGEST_MEMORY_LIMIT: not a memory size"):
        ingest_gps(con, [good], vehicle="car")
    assert con.execute("SELECT count(*) FROM canary").fetchone() == (0,)
    monkeypatch.setenv("KERB_INGEST_MEMORY_LIMIT", "512MiB")
    assert ingest_gps(con, [good], vehicle="car")["rows_ok"] == 5
    cp = kerb("runs", db=tmp_db, env={"KERB_LOCK_WAIT_S": "abc"})
    assert cp.returncode == 2 and "KERB_LOCK_WAIT_S" in cp.stderr and "Traceback" not in cp.stderr


def test_gzip_reader_sees_same_bytes_under_caps(tmp_path):
    from pipeline.ingest.textio import OVERLONG, limits, open_binary

    lines = [b"a" * 10, b"b" * 70_000, b"c" * 5, b"d" * 65_536, b"e" * 65_537, b""]
    raw = b"\n".join(lines)
    (tmp_path / "x.gz").write_bytes(gzip.compress(raw))
    with limits(**SMALL), open_binary(tmp_path / "x.gz") as f:
        got = f.read().split(b"\n")
    assert got == [b"a" * 10, OVERLONG, b"c" * 5, b"d" * 65_536, OVERLONG, b""]
