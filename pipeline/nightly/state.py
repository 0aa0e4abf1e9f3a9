"""Input fingerprints and table checksums: how the nightly knows what is new.

A step runs only when the fingerprint of its inputs differs from the one recorded in
``nightly_state`` when it last completed. Fingerprints are order-independent sums of DuckDB
row hashes, so they cost one scan and do not depend on physical row order; the same function
gives the table checksums the reliability suite compares between a killed-and-rerun batch
and an uninterrupted one.
"""

from __future__ import annotations

import hashlib
import json
import os
from concurrent.futures import ThreadPoolExecutor
from datetime import datetime, timezone
from pathlib import Path

import duckdb
import pandas as pd

from pipeline.db import table_exists
from pipeline.safeio import file_sha256

#: Columns that differ between two runs over the same inputs: run-log ids and wall-clock times
#: (``validation.wall_s`` is the replay's own duration), the file-system metadata of the hash
#: cache, and the bytes of export files (they carry their creation time). Everything else
#: must be identical.
VOLATILE_COLUMNS = frozenset({
    "run_id", "schedule_run_id", "ingested_at", "created_at", "updated_at", "exported_at",
    "started_at", "ended_at", "mtime_ns", "export_sha256", "wall_s",
    # how many times a file was exported (a kill before the nightly's bookkeeping commit makes one
    # more) and the id of a key made afresh by every `make demo`
    "export_version", "key_id",
})
#: Rows that carry a wall-clock time in key/value tables (left out of checksums).
VOLATILE_ROWS = {"network_meta": "key NOT IN ('built_at')"}
#: Tables left out of checksums entirely: the run log (how many attempts a batch took is
#: exactly what a kill changes) and the path/mtime hash cache.
VOLATILE_TABLES = frozenset({"runs", "nightly_files"})


def columns(con: duckdb.DuckDBPyConnection, table: str) -> list[str]:
    """Column names of ``table`` in definition order."""
    return [r[0] for r in con.execute(
        "SELECT column_name FROM information_schema.columns WHERE table_name = ? ORDER BY ordinal_position",
        [table]).fetchall()]


def rows_fingerprint(con: duckdb.DuckDBPyConnection, table: str, where: str = "", params: list | None = None,
                     exclude: frozenset[str] | set[str] = VOLATILE_COLUMNS) -> str:
    """Order-independent fingerprint of the rows of ``table`` (optionally filtered).

    Parameters
    ----------
    con : duckdb.DuckDBPyConnection
    table : str
        Table name (absent tables fingerprint as ``"absent"``).
    where : str, optional
        SQL condition, e.g. ``"vehicle_id = ?"``.
    params : list, optional
        Values for the ``?`` in ``where``.
    exclude : set of str
        Columns left out (volatile ones by default).

    Returns
    -------
    str
        ``"<row count>:<sum of row hashes>"``.
    """
    if not table_exists(con, table):
        return "absent"
    cols = [c for c in columns(con, table) if c not in exclude]
    if not cols:
        n = con.execute(f"SELECT count(*) FROM {table}" + (f" WHERE {where}" if where else ""), params or []).fetchone()[0]
        return f"{n}:0"
    expr = ", ".join(f'"{c}"' for c in cols)
    n, h = con.execute(
        f"SELECT count(*), coalesce(sum(hash({expr})::HUGEINT), 0) FROM {table}" + (f" WHERE {where}" if where else ""),
        params or []).fetchone()
    return f"{n}:{h}"


def combine(*parts) -> str:
    """One short fingerprint of several parts (strings, numbers, dicts, lists)."""
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:32]


def table_checksums(con: duckdb.DuckDBPyConnection) -> dict[str, str]:
    """Checksum of every table except :data:`VOLATILE_TABLES`, without :data:`VOLATILE_COLUMNS`.

    Two databases built from the same inputs must give equal dicts, however many kills and
    reruns one of them took.
    """
    names = [r[0] for r in con.execute(
        "SELECT table_name FROM information_schema.tables WHERE table_schema = 'main' AND table_type = 'BASE TABLE' "
        "ORDER BY table_name").fetchall()]
    return {t: rows_fingerprint(con, t, VOLATILE_ROWS.get(t, "")) for t in names if t not in VOLATILE_TABLES}


def get_state(con: duckdb.DuckDBPyConnection, step: str, scope: str = "") -> str | None:
    """The fingerprint ``step`` last completed on for ``scope`` (None if never)."""
    r = con.execute("SELECT fingerprint FROM nightly_state WHERE step = ? AND scope = ?", [step, scope]).fetchone()
    return r[0] if r else None


def set_state(con: duckdb.DuckDBPyConnection, step: str, scope: str, fingerprint: str, run_id: int | None) -> None:
    """Record that ``step`` completed for ``scope`` on ``fingerprint`` (call inside a stage_run)."""
    con.execute(
        "INSERT OR REPLACE INTO nightly_state (step, scope, fingerprint, run_id, updated_at) VALUES (?, ?, ?, ?, ?)",
        [step, scope, fingerprint, run_id, datetime.now(timezone.utc)])


class FileHashes:
    """SHA-256 of inbox files, re-hashed only when a file's size or mtime changed since last seen.

    The cache (``nightly_files``) is read once per batch; new rows are written by :meth:`flush`
    in autocommit (it is only a cache: a lost row costs a re-hash, never a wrong answer, since
    size and mtime must both match).
    """

    def __init__(self, con: duckdb.DuckDBPyConnection):
        self.con = con
        self.known = {r[0]: (r[1], r[2], r[3]) for r in con.execute(
            "SELECT path, size, mtime_ns, sha256 FROM nightly_files").fetchall()}
        self._new: list[tuple] = []

    def sha256(self, path: str | os.PathLike) -> str:
        """The file's SHA-256 (from the cache when size and mtime are unchanged)."""
        row = self._hash_new(path)
        if row is None:
            return self.known[str(Path(path).resolve())][2]
        self.known[row[0]] = row[1:]
        self._new.append(row)
        return row[3]

    def prefetch(self, paths, threads: int, before=None) -> int:
        """Hash the ``paths`` not in the cache on ``threads`` threads, so :meth:`sha256` finds them.

        hashlib releases the GIL on the blocks it digests, so a 2.5 GB inbox hashes on every
        core the batch has; results and the cache are the same as hashing one by one.
        ``before``: called first when there is anything to hash. Returns how many were hashed.
        """
        todo = []
        for path in paths:
            p = Path(path).resolve()
            st = p.stat()
            r = self.known.get(str(p))
            if not (r and r[0] == st.st_size and r[1] == st.st_mtime_ns):
                todo.append(p)
        if not todo:
            return 0
        if before is not None:
            before()
        with ThreadPoolExecutor(max(1, threads)) as ex:
            for row in ex.map(self._hash_new, todo):
                if row is not None:
                    self.known[row[0]] = row[1:]
                    self._new.append(row)
        return len(todo)

    def _hash_new(self, path) -> tuple | None:
        """``(resolved path, size, mtime_ns, sha256)`` of a file not in the cache (None: cached)."""
        p = Path(path).resolve()
        st = p.stat()
        r = self.known.get(str(p))
        if r and r[0] == st.st_size and r[1] == st.st_mtime_ns:
            return None
        return str(p), st.st_size, st.st_mtime_ns, file_sha256(p)

    def flush(self) -> None:
        """Write the hashes computed since the last flush to the cache in one statement
        (one autocommit per file cost the nightly's single writer ~10 ms a file)."""
        if self._new:
            rows = pd.DataFrame(self._new, columns=["path", "size", "mtime_ns", "sha256"])  # noqa: F841 (read by SQL)
            self.con.execute("INSERT OR REPLACE INTO nightly_files (path, size, mtime_ns, sha256) "
                             "SELECT path, size, mtime_ns, sha256 FROM rows")
            self._new = []


def ingested_set(con: duckdb.DuckDBPyConnection) -> set[tuple[str, str]]:
    """``(sha256, kind)`` of every file already in ``ingested_files``."""
    return {(r[0], r[1]) for r in con.execute("SELECT sha256, kind FROM ingested_files").fetchall()}


#: Tables a vehicle's mining reads / planning reads (their rows for that vehicle).
MINE_INPUTS = ("trips", "matched_segments", "can_signals")
PLAN_INPUTS = ("routes", "transitions", "segment_energy", "segment_flow")
#: What the adaptive policy is planned from (the plan inputs plus the matched trips behind Robust's reserve).
POLICY_INPUTS = PLAN_INPUTS + ("matched_segments",)


def vehicle_fingerprint(con, tables, vehicle: str) -> dict:
    """Fingerprints of the vehicle's rows in ``tables`` (whole table for fleet-wide ones)."""
    return {t: rows_fingerprint(con, t, "vehicle_id = ?", [vehicle]) if "vehicle_id" in columns(con, t)
            else rows_fingerprint(con, t) for t in tables}
