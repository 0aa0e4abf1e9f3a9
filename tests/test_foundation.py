"""The foundation: schema is idempotent, runs are logged atomically, the CLI fails cleanly."""

from __future__ import annotations

import json

import pytest

from pipeline import db as kdb
from pipeline.errors import KerbError


def test_schema_is_idempotent(tmp_db):
    con = kdb.connect(tmp_db)
    tables1 = sorted(r[0] for r in con.execute("SELECT table_name FROM information_schema.tables").fetchall())
    kdb.ensure_schema(con)
    con.close()
    con = kdb.connect(tmp_db)
    tables2 = sorted(r[0] for r in con.execute("SELECT table_name FROM information_schema.tables").fetchall())
    assert tables1 == tables2
    for t in ["runs", "segments", "segment_successors", "ingested_files", "quarantine", "gps_points",
              "can_signals", "trips", "matched_segments", "routes", "transitions", "segment_energy",
              "pedestrian_density", "schedules"]:
        assert t in tables1


def test_stage_run_commits_rows_and_status_together(tmp_db):
    con = kdb.connect(tmp_db)
    with kdb.stage_run(con, "demo", {"a": 1}) as rec:
        con.execute("INSERT INTO network_meta VALUES ('k', 'v')")
        rec.rows_out = 1
    with pytest.raises(RuntimeError):
        with kdb.stage_run(con, "demo"):
            con.execute("INSERT INTO network_meta VALUES ('k2', 'v2')")
            raise RuntimeError("boom")
    assert con.execute("SELECT key FROM network_meta ORDER BY key").fetchall() == [("k",)]
    st = con.execute("SELECT status, rows_out FROM runs ORDER BY run_id").fetchall()
    assert st == [("ok", 1), ("failed", 0)]


def test_dead_running_rows_are_marked_aborted(tmp_db):
    con = kdb.connect(tmp_db)
    con.execute("INSERT INTO runs (run_id, stage, started_at, status) VALUES (99, 'x', now(), 'running')")
    con.close()
    con = kdb.connect(tmp_db)
    assert con.execute("SELECT status FROM runs WHERE run_id = 99").fetchone()[0] == "aborted"


def test_read_only_missing_db_is_a_clear_error(tmp_path):
    with pytest.raises(KerbError, match="does not exist"):
        kdb.connect(tmp_path / "nope.duckdb", read_only=True)


def test_cli_global_options_before_and_after(tmp_db, kerb):
    kdb.connect(tmp_db).close()
    a = kerb("--db", str(tmp_db), "--json", "runs")
    b = kerb("runs", "--json", "--db", str(tmp_db))
    assert a.returncode == 0 and b.returncode == 0, a.stderr + b.stderr
    assert json.loads(a.stdout) == json.loads(b.stdout) == []


def test_cli_bad_db_is_one_line(tmp_path, kerb):
    cp = kerb("--db", str(tmp_path / "missing.duckdb"), "runs")
    assert cp.returncode != 0
    assert cp.stderr.strip().count("\n") == 0 and "missing.duckdb" in cp.stderr
    assert "Traceback" not in cp.stderr
