"""The DuckDB database: connection, schema, and the run log every stage writes.

One DuckDB file holds everything (``data/kerb.duckdb`` by default, env ``KERB_DB``).
The schema is the set of idempotent DDL files in ``sql/`` (one per table), applied in
file-name order on every read-write connection, so an old database is brought up to date
and a new one is created the same way.

A DuckDB file admits one read-write process *or* many read-only ones. Stages run inside
:func:`stage_run`, which commits the stage's rows and its ``runs`` row in one transaction:
a killed stage leaves no partial result behind, only a ``runs`` row marked ``aborted``
on the next start.
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import duckdb

from pipeline import DEFAULT_DB
from pipeline.errors import KerbError

#: Repository folder holding one DDL file per table.
SQL_DIR = Path(__file__).resolve().parents[1] / "sql"



def default_db_path() -> Path:
    """Return the database path from ``KERB_DB`` or the default ``data/kerb.duckdb``."""
    return Path(os.environ.get("KERB_DB", str(DEFAULT_DB)))


def artefact_dir(db_path: str | os.PathLike) -> Path:
    """Folder beside the database for files that do not fit in tables (the SUMO net, ...).

    ``data/kerb.duckdb`` -> ``data/kerb.sumo/``.
    """
    p = Path(db_path)
    return p.with_name(p.stem + ".sumo")


def snapshot_path(db_path: str | os.PathLike) -> Path:
    """Read-only copy of the last complete state, published by the nightly batch.

    ``data/kerb.duckdb`` -> ``data/kerb.snapshot.duckdb``. Readers fall back to it while a
    writer holds the database (see :func:`connect`).
    """
    p = Path(db_path)
    return p.with_name(p.stem + ".snapshot" + (p.suffix or ".duckdb"))


def _is_lock_error(e: Exception) -> bool:
    return "lock" in str(e).lower()


def ddl_files() -> list[Path]:
    """The DDL files in the order they are applied."""
    return sorted(SQL_DIR.glob("*.sql"))


def ensure_schema(con: duckdb.DuckDBPyConnection) -> None:
    """Apply every DDL file in ``sql/`` (all are idempotent: ``CREATE ... IF NOT EXISTS``)."""
    for f in ddl_files():
        con.execute(f.read_text())


def db_files(con) -> list[str]:
    """The database file(s) behind ``con`` and their WAL: what no export or report may replace."""
    out = []
    for (path,) in con.execute("SELECT path FROM duckdb_databases() WHERE path IS NOT NULL").fetchall():
        out += [path, path + ".wal"]
    return out


def _lock_wait_s() -> float:
    """``KERB_LOCK_WAIT_S`` (default 30): seconds a writer waits for the database lock."""
    raw = os.environ.get("KERB_LOCK_WAIT_S", "30")
    try:
        v = float(raw)
    except ValueError:
        v = float("nan")
    if not (0 <= v <= 86400):
        raise KerbError(f"KERB_LOCK_WAIT_S: must be a number of seconds in 0..86400, got {raw[:40]!r}")
    return v


def connect(db_path: str | os.PathLike | None = None, read_only: bool = False) -> duckdb.DuckDBPyConnection:
    """Open the kerb database.

    Parameters
    ----------
    db_path : path, optional
        Database file; defaults to :func:`default_db_path`.
    read_only : bool
        Open read-only (many readers may do so at once; no schema changes). While a writer
        holds the file, the reader gets the latest snapshot (:func:`snapshot_path`) instead,
        with a one-line note on stderr.

    Returns
    -------
    duckdb.DuckDBPyConnection

    Raises
    ------
    KerbError
        When the file cannot be opened (locked by a writer, not a DuckDB file, missing when
        read-only).
    """
    path = Path(db_path) if db_path is not None else default_db_path()
    if read_only and not path.exists():
        raise KerbError(f"{path}: database does not exist (run `kerb network build` first)")
    if not read_only:
        path.parent.mkdir(parents=True, exist_ok=True)
    # A writer waits briefly for readers to let go (they hold the file for well under a
    # second); a reader blocked by a writer answers from the last published snapshot.
    deadline = time.monotonic() + _lock_wait_s()
    while True:
        try:
            con = duckdb.connect(str(path), read_only=read_only)
            break
        except duckdb.IOException as e:
            first = str(e).splitlines()[0]
            if _is_lock_error(e) and read_only:
                snap = snapshot_path(path)
                try:
                    con = duckdb.connect(str(snap), read_only=True)
                except duckdb.Error:
                    raise KerbError(f"{path}: database is being written by another process and no "
                                    f"snapshot ({snap}) is available yet: {first}") from None
                sys.stderr.write(f"kerb: note: {path} is busy (a writer holds it); answering from snapshot {snap}\n")
                return con
            if _is_lock_error(e) and time.monotonic() < deadline:
                time.sleep(0.1)
                continue
            raise KerbError(f"{path}: cannot open database: {first}") from None
        except duckdb.Error as e:
            first = str(e).splitlines()[0]
            raise KerbError(f"{path}: not a usable DuckDB database: {first}") from None
    if not read_only:
        ensure_schema(con)
        # Only one read-write process can hold the file, so a 'running' row is a dead run.
        con.execute(
            "UPDATE runs SET status = 'aborted', ended_at = now() WHERE status = 'running'"
        )
    return con


def table_exists(con: duckdb.DuckDBPyConnection, name: str) -> bool:
    """True when ``name`` is a table in the main schema."""
    return bool(
        con.execute(
            "SELECT count(*) FROM information_schema.tables WHERE table_name = ?", [name]
        ).fetchone()[0]
    )


@contextmanager
def registered(con: duckdb.DuckDBPyConnection, name: str, frame) -> Iterator[str]:
    """``frame`` (pandas or Arrow) visible to SQL as the view ``name`` for the block, and
    unregistered however the block ends (an error inside a stage must not leave it behind)."""
    con.register(name, frame)
    try:
        yield name
    finally:
        con.unregister(name)


def insert_frame(con: duckdb.DuckDBPyConnection, table: str, frame, columns=None, select: str = "*",
                 verb: str = "INSERT", by_name: bool = False, params: list | None = None) -> int:
    """Write a frame into a table: ``{verb} INTO table [BY NAME] [(columns)] SELECT {select} FROM frame``.

    Parameters
    ----------
    con : duckdb.DuckDBPyConnection
    table : str
    frame : pandas.DataFrame or pyarrow.Table
    columns : sequence of str, optional
        The table's columns to fill (default: all, in order, or by name with ``by_name``).
    select : str
        What to select from the frame (casts, ``?`` placeholders for ``params``).
    verb : str
        ``INSERT``, ``INSERT OR REPLACE`` or ``INSERT OR IGNORE``.
    by_name : bool
        Match the frame's columns to the table's by name.
    params : list, optional
        Values for the ``?`` in ``select``.

    Returns
    -------
    int
        Rows written.
    """
    cols = f" ({', '.join(columns)})" if columns else ""
    with registered(con, "_kerb_frame", frame):
        return int(con.execute(f"{verb} INTO {table}{' BY NAME' if by_name else ''}{cols} SELECT {select} "
                               "FROM _kerb_frame", params or []).fetchone()[0])


@dataclass
class RunRecord:
    """What a stage reports about itself; filled in by the stage inside :func:`stage_run`."""

    run_id: int
    stage: str
    rows_in: int = 0
    rows_out: int = 0
    message: str = ""
    extra: dict = field(default_factory=dict)


@contextmanager
def stage_run(con: duckdb.DuckDBPyConnection, stage: str, params: dict | None = None) -> Iterator[RunRecord]:
    """Run a stage atomically and log it in ``runs``.

    The ``runs`` row is committed first with status ``running``; the stage's writes and the
    final status are committed together, so a crash leaves either the whole result or none.

    Parameters
    ----------
    con : duckdb.DuckDBPyConnection
        A read-write connection.
    stage : str
        Stage name (``network``, ``ingest.gps``, ``match``, ...).
    params : dict, optional
        Parameters worth keeping (stored as JSON).

    Yields
    ------
    RunRecord
        Set ``rows_in``, ``rows_out`` and ``message`` on it.
    """
    # DuckDB does not restore a sequence's position from the WAL after a kill -9 (nextval
    # restarts below ids already committed), so never hand out an id at or below the largest.
    run_id = con.execute(
        "SELECT greatest(nextval('runs_seq'), (SELECT coalesce(max(run_id), 0) + 1 FROM runs))").fetchone()[0]
    con.execute(
        "INSERT INTO runs (run_id, stage, started_at, status, params) VALUES (?, ?, ?, 'running', ?)",
        [run_id, stage, datetime.now(timezone.utc), json.dumps(params or {}, default=str, sort_keys=True)],
    )
    rec = RunRecord(run_id=run_id, stage=stage)
    con.execute("BEGIN TRANSACTION")
    try:
        yield rec
    except BaseException as exc:
        con.execute("ROLLBACK")
        status = "failed" if isinstance(exc, Exception) else "aborted"
        con.execute(
            "UPDATE runs SET status = ?, ended_at = ?, message = ? WHERE run_id = ?",
            [status, datetime.now(timezone.utc), str(exc).splitlines()[0] if str(exc) else type(exc).__name__, run_id],
        )
        raise
    con.execute(
        "UPDATE runs SET status = 'ok', ended_at = ?, rows_in = ?, rows_out = ?, message = ? WHERE run_id = ?",
        [datetime.now(timezone.utc), rec.rows_in, rec.rows_out, rec.message, run_id],
    )
    con.execute("COMMIT")
