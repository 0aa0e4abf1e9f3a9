"""Queries while a writer holds the database: readers answer from the last snapshot.

A real second process holds the DuckDB file read-write (as the nightly does) while the real
CLI (`kerb runs`) runs as reader processes.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
import time

import duckdb

from pipeline.db import connect, snapshot_path, stage_run
from pipeline.nightly.snapshot import clean_stale, publish_snapshot
from pipeline.nightly.state import rows_fingerprint, table_checksums
from tests.support import REPO, run_kerb


def _holder(db, seconds: float) -> subprocess.Popen:
    """A process that writes one committed run, publishes a snapshot, writes one more, then holds the file."""
    code = textwrap.dedent(f"""
        import sys, time
        sys.path.insert(0, {str(REPO)!r})
        from pipeline.db import connect, stage_run
        from pipeline.nightly.snapshot import publish_snapshot
        con = connect({str(db)!r})
        with stage_run(con, "before-snapshot") as rec:
            rec.rows_out = 1
        publish_snapshot(con, {str(db)!r})
        with stage_run(con, "after-snapshot") as rec:
            rec.rows_out = 2
        print("ready", flush=True)
        time.sleep({seconds})
    """)
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, cwd=REPO)
    assert p.stdout.readline().strip() == "ready"
    return p


def test_reader_falls_back_to_snapshot_while_writer_holds_db(tmp_db):
    holder = _holder(tmp_db, 60)
    try:
        cp = run_kerb("runs", "--json", db=tmp_db)
        assert cp.returncode == 0, cp.stderr
        stages = [r["stage"] for r in json.loads(cp.stdout)]
        # The snapshot was taken between the two runs: the reader sees the first, not the second.
        assert stages == ["before-snapshot"]
        assert "answering from snapshot" in cp.stderr and str(snapshot_path(tmp_db)) in cp.stderr
    finally:
        holder.kill()
        holder.wait()
    # With the writer gone the reader sees the live database again (both runs), with no note.
    cp = run_kerb("runs", "--json", db=tmp_db)
    assert cp.returncode == 0, cp.stderr
    assert [r["stage"] for r in json.loads(cp.stdout)] == ["after-snapshot", "before-snapshot"]
    assert "snapshot" not in cp.stderr


def test_reader_without_snapshot_gets_one_clear_error(tmp_db):
    code = f"import sys,time; sys.path.insert(0,{str(REPO)!r}); from pipeline.db import connect; " \
           f"c=connect({str(tmp_db)!r}); print('ready', flush=True); time.sleep(60)"
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, cwd=REPO)
    try:
        assert p.stdout.readline().strip() == "ready"
        cp = run_kerb("runs", db=tmp_db)
        assert cp.returncode == 2
        assert cp.stderr.startswith("kerb: error:") and "no snapshot" in cp.stderr
        assert "Traceback" not in cp.stderr
    finally:
        p.kill()
        p.wait()


def test_writer_keeps_its_lock_through_a_snapshot(tmp_db):
    # POSIX locks drop when the writer process closes any descriptor of the file; the
    # snapshot copy must not do that, or a second writer could open the file.
    con = connect(tmp_db)
    publish_snapshot(con, tmp_db)
    cp = subprocess.run([sys.executable, "-c", f"import duckdb; duckdb.connect({str(tmp_db)!r})"],
                        capture_output=True, text=True)
    assert cp.returncode != 0 and "lock" in cp.stderr.lower()
    con.close()


def test_snapshot_equals_committed_state_and_stale_temps_are_cleaned(tmp_db):
    con = connect(tmp_db)
    with stage_run(con, "x") as rec:
        con.execute("INSERT INTO quarantine (source_path, row_number, reason, raw) VALUES ('f', 1, 'r', 'raw')")
        rec.rows_out = 1
    snap = publish_snapshot(con, tmp_db)
    live = table_checksums(con)
    s = duckdb.connect(str(snap), read_only=True)
    assert table_checksums(s) == live
    assert rows_fingerprint(s, "quarantine").startswith("1:")
    s.close()
    stale = snap.with_name(f".{snap.name}.999.tmp")
    stale.write_bytes(b"partial")
    assert clean_stale(tmp_db) == 1 and not stale.exists()
    con.close()


def test_many_readers_during_a_writer_never_fail(tmp_db):
    """Readers started back to back while a writer commits and republishes: none fails."""
    code = textwrap.dedent(f"""
        import sys, time
        sys.path.insert(0, {str(REPO)!r})
        from pipeline.db import connect, stage_run
        from pipeline.nightly.snapshot import publish_snapshot
        con = connect({str(tmp_db)!r})
        publish_snapshot(con, {str(tmp_db)!r})
        print("ready", flush=True)
        t = time.time()
        while time.time() - t < 8:
            with stage_run(con, "tick") as rec:
                rec.rows_out = 1
            publish_snapshot(con, {str(tmp_db)!r})
    """)
    w = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, cwd=REPO)
    assert w.stdout.readline().strip() == "ready"
    issued = failed = 0
    t0 = time.time()
    while w.poll() is None and time.time() - t0 < 20:
        cp = run_kerb("runs", "--json", "--limit", "3", db=tmp_db)
        issued += 1
        failed += cp.returncode != 0
    w.wait()
    assert issued >= 3 and failed == 0


def test_run_ids_stay_unique_after_kill9(tmp_db):
    """Found by the kill -9 suite: DuckDB loses the sequence position on kill -9 (WAL replay)."""
    code = textwrap.dedent(f"""
        import os, sys
        sys.path.insert(0, {str(REPO)!r})
        from pipeline.db import connect, stage_run
        con = connect({str(tmp_db)!r})
        for _ in range(3):
            with stage_run(con, "x"):
                pass
        os.kill(os.getpid(), 9)
    """)
    subprocess.run([sys.executable, "-c", code], cwd=REPO)
    con = connect(tmp_db)
    with stage_run(con, "after-kill") as rec:
        pass
    assert rec.run_id == 4
    assert con.execute("SELECT count(DISTINCT run_id) FROM runs").fetchone()[0] == 4
    con.close()
