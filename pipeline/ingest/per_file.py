"""The per-file loop shared by every ingest command: hash, skip if seen, one transaction each.

Each file's rows, its ``ingested_files`` row and its quarantine rows are committed together
in one :func:`pipeline.db.stage_run`, so a killed run leaves whole files or nothing, and a
rerun skips what is already in (same SHA-256 = same file, whatever its name).
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Callable

from pipeline.constructs.trace import FileResult
from pipeline.db import stage_run
from pipeline.errors import InputFileError, KerbError
from pipeline.ingest.files import is_ingested, record_file
from pipeline.progress import step
from pipeline.safeio import check_id, file_sha256

#: DuckDB memory cap while ingesting (env KERB_INGEST_MEMORY_LIMIT); bigger files spill to disk.
INGEST_MEMORY_LIMIT = "1GB"
#: What a memory size may look like (DuckDB's own units); nothing else reaches the SET statement.
_SIZE = re.compile(r"(\d{1,6}(?:\.\d{1,3})?) ?(B|[KMGT]i?B)", re.IGNORECASE)


def memory_limit(raw: str) -> str:
    """A DuckDB memory size checked to be only digits and a unit (e.g. ``1GB``, ``512 MiB``).

    Raises
    ------
    KerbError
        Anything else: the value is about to be part of an SQL statement.
    """
    m = _SIZE.fullmatch(raw.strip())
    if not m:
        raise KerbError(f"KERB_INGEST_MEMORY_LIMIT: not a memory size like 1GB or 512MiB: {raw[:40]!r}")
    return f"{m.group(1)}{m.group(2)}"

#: load(con, path, sha256, run_id) -> FileResult (without the ingested_files row).
Loader = Callable[..., FileResult]


def ingest_files(con, paths, kind: str, load: Loader, params: dict | None = None,
                 vehicle_id: str | None = None) -> dict:
    """Ingest files one by one, each in its own transaction.

    Parameters
    ----------
    con : duckdb.DuckDBPyConnection
    paths : list of path
    kind : str
        ``gps`` / ``can`` / ``obd``: the ``ingested_files.kind`` and the run's stage name suffix.
    load : callable
        Reads one file and writes its rows; returns a FileResult.
    params : dict, optional
        Logged with each run.
    vehicle_id : str, optional
        Recorded in ``ingested_files`` (None when the file names its vehicles).

    Returns
    -------
    dict
        ``files``, ``files_ingested``, ``files_skipped_as_already_ingested``, ``rows_ok``,
        ``rows_bad``, the sums of every numeric ``extra`` entry, ``per_file``.
    """
    if vehicle_id is not None:
        check_id(vehicle_id, "--vehicle")
    out = {"files": 0, "files_ingested": 0, "files_skipped_as_already_ingested": 0,
           "rows_ok": 0, "rows_bad": 0}
    per_file = []
    sums: dict = {}
    # DuckDB's own progress bar would write into the terminal (and around --json output).
    con.execute("SET enable_progress_bar = false")
    # A file is one transaction, so its sorts/joins/updates must spill rather than grow with
    # the file: cap DuckDB's memory for the ingest (restored afterwards).
    limit = memory_limit(os.environ.get("KERB_INGEST_MEMORY_LIMIT", INGEST_MEMORY_LIMIT))
    old_limit = memory_limit(con.execute("SELECT current_setting('memory_limit')").fetchone()[0])
    con.execute(f"SET memory_limit = '{limit}'")  # SET takes no parameters; both values are checked sizes
    try:
        return _ingest_each(con, paths, kind, load, params, vehicle_id, out, per_file, sums)
    finally:
        con.execute(f"SET memory_limit = '{old_limit}'")


def _ingest_each(con, paths, kind, load, params, vehicle_id, out, per_file, sums) -> dict:
    for p in paths:
        path = Path(p)
        out["files"] += 1
        if not path.is_file():
            raise InputFileError(path, "file not found" if not path.exists() else "not a regular file")
        sha = file_sha256(path)
        if is_ingested(con, sha, kind):
            out["files_skipped_as_already_ingested"] += 1
            per_file.append({"path": str(path), "sha256": sha, "skipped": True})
            step(f"{path.name}: already ingested (sha256 {sha[:12]}), skipped")
            continue
        step(f"ingesting {path.name} ({kind})")
        with stage_run(con, f"ingest.{kind}", dict(params or {}, file=str(path), sha256=sha)) as rec:
            fr = load(con, path, sha, rec.run_id)
            vid = vehicle_id if vehicle_id is not None else (fr.vehicles[0] if len(fr.vehicles) == 1 else None)
            record_file(con, sha, path, kind, vid, fr.rows_ok, fr.rows_bad, rec.run_id)
            rec.rows_in = fr.rows_ok + fr.rows_bad
            rec.rows_out = fr.rows_ok
            rec.message = f"{path.name}: {fr.rows_ok} ok, {fr.rows_bad} quarantined"
        out["files_ingested"] += 1
        out["rows_ok"] += fr.rows_ok
        out["rows_bad"] += fr.rows_bad
        for k, v in fr.extra.items():
            if isinstance(v, (int, float)) and not isinstance(v, bool):
                sums[k] = sums.get(k, 0) + v
        per_file.append({"path": str(path), "sha256": sha, "skipped": False, "rows_ok": fr.rows_ok,
                         "rows_bad": fr.rows_bad, "vehicles": fr.vehicles, **fr.extra})
    out.update(sums)
    out["per_file"] = per_file
    return out
