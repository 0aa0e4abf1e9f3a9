"""Input files as units of work: content hash, idempotency, quarantine rows.

A file is identified by the SHA-256 of its bytes (:func:`pipeline.safeio.file_sha256`), so the same file under another name is
still recognised, and an edited file is new. Every stage that reads files (GPS, CAN, OBD,
pedestrian density) records each file in ``ingested_files`` inside the same transaction as
its rows, so "already ingested" means "its rows are in the database".
"""

from __future__ import annotations

from datetime import datetime, timezone
from pathlib import Path

import duckdb
import pandas as pd


def is_ingested(con: duckdb.DuckDBPyConnection, sha256: str, kind: str) -> bool:
    """True when a file with this content was already ingested as ``kind``.

    Parameters
    ----------
    con : duckdb.DuckDBPyConnection
    sha256 : str
        From :func:`file_sha256`.
    kind : str
        ``gps``, ``can``, ``obd`` or ``density``.
    """
    return bool(
        con.execute(
            "SELECT count(*) FROM ingested_files WHERE sha256 = ? AND kind = ?", [sha256, kind]
        ).fetchone()[0]
    )


def record_file(con: duckdb.DuckDBPyConnection, sha256: str, path, kind: str, vehicle_id: str | None,
                rows_ok: int, rows_bad: int, run_id: int | None) -> None:
    """Write the ``ingested_files`` row of one file (call inside the file's transaction).

    Parameters
    ----------
    con : duckdb.DuckDBPyConnection
    sha256, path, kind, vehicle_id
        Identity of the file; ``vehicle_id`` may be None (a file naming several vehicles,
        or one with no vehicle such as pedestrian counts).
    rows_ok, rows_bad : int
        Rows kept and rows quarantined.
    run_id : int, optional
        The ``runs`` row of the stage run.
    """
    record_files(con, [(sha256, path, kind, vehicle_id, rows_ok, rows_bad)], run_id)


def record_files(con: duckdb.DuckDBPyConnection, files: list[tuple], run_id: int | None) -> int:
    """The ``ingested_files`` rows of many files in one insert (a batch's files, one transaction).

    ``files``: ``(sha256, path, kind, vehicle_id, rows_ok, rows_bad)`` each, as for
    :func:`record_file`. One statement instead of one per file: the nightly's single writer
    spent ~10 ms an insert, thousands of times a batch. Returns the rows written.
    """
    if not files:
        return 0
    df = pd.DataFrame({
        "sha256": pd.array([f[0] for f in files], dtype="string"),
        "path": pd.array([str(Path(f[1])) for f in files], dtype="string"),
        "kind": pd.array([f[2] for f in files], dtype="string"),
        "vehicle_id": pd.array([f[3] for f in files], dtype="string"),
        "rows_ok": pd.array([int(f[4]) for f in files], dtype="Int64"),
        "rows_bad": pd.array([int(f[5]) for f in files], dtype="Int64"),
        "ingested_at": pd.Timestamp(datetime.now(timezone.utc)),
        "run_id": pd.array([run_id] * len(files), dtype="Int64"),
    })
    con.from_df(df).insert_into("ingested_files")
    return len(files)


def quarantine(con: duckdb.DuckDBPyConnection, source_path, rows: list[tuple[int, str, str]],
               file_sha256: str | None, run_id: int | None) -> int:
    """Write quarantine rows for one file (call inside the file's transaction).

    Parameters
    ----------
    con : duckdb.DuckDBPyConnection
    source_path : path
        The file the rows came from.
    rows : list of (row_number, reason, raw)
        ``row_number`` as the user would count it in the file (None when not row-based),
        ``reason`` a short human sentence, ``raw`` the offending text.
    file_sha256 : str, optional
    run_id : int, optional

    Returns
    -------
    int
        Number of rows written.
    """
    return quarantine_files(con, [(source_path, rows, file_sha256)], run_id)


def quarantine_files(con: duckdb.DuckDBPyConnection, files: list[tuple], run_id: int | None) -> int:
    """Quarantine rows of many files in one insert: ``files`` is ``(source_path, rows, file_sha256)``
    each (``rows`` as for :func:`quarantine`); rows go in file order, each file's in its order."""
    files = [f for f in files if f[1]]
    if not files:
        return 0
    rows = [r for f in files for r in f[1]]
    df = pd.DataFrame(
        {
            "source_path": [str(Path(f[0])) for f in files for _ in f[1]],
            "row_number": pd.array([r[0] for r in rows], dtype="Int64"),
            "reason": [str(r[1]) for r in rows],
            "raw": [None if r[2] is None else str(r[2]) for r in rows],
            "file_sha256": [f[2] for f in files for _ in f[1]],
            "run_id": pd.array([run_id] * len(rows), dtype="Int64"),
        }
    )
    # A relation, not a registered frame: inside the file's open transaction a registered
    # frame would be kept alive until the commit.
    con.from_df(df).insert_into("quarantine")
    return len(rows)
