"""Read-only snapshots: what queries see while the nightly batch holds the database.

DuckDB admits one writer process, so while the nightly runs, ``kerb schedule show`` /
``kerb predict`` / ``kerb runs`` open :func:`pipeline.db.snapshot_path` instead (see
:func:`pipeline.db.connect`). The writer publishes a snapshot after stage commits: it
checkpoints (so the file holds every committed row and the WAL is empty), copies the file to a
temporary name, fsyncs it, and renames it over the previous snapshot. A reader therefore sees
either the old or the new complete snapshot, never a half-written one.

The copy runs in a child process (``cp``) on purpose: POSIX record locks belong to a process
and are dropped when *any* descriptor of the file is closed in that process, so opening and
closing the database file in the writer itself (``shutil.copyfile``) would silently release
the writer's lock.
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import duckdb

from pipeline.db import snapshot_path
from pipeline.errors import KerbError

#: Above this size a snapshot is published only at the end of the nightly (copying costs I/O).
CHEAP_BYTES = int(os.environ.get("KERB_SNAPSHOT_CHEAP_BYTES", str(256 << 20)))


def _fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def publish_snapshot(con: duckdb.DuckDBPyConnection, db_path: str | os.PathLike) -> Path:
    """Publish a read-only copy of the committed state of ``db_path``.

    Parameters
    ----------
    con : duckdb.DuckDBPyConnection
        The writer's connection (no open transaction).
    db_path : path
        The database file ``con`` is connected to.

    Returns
    -------
    Path
        The snapshot file.
    """
    src = Path(db_path)
    dst = snapshot_path(src)
    tmp = dst.with_name(f".{dst.name}.{os.getpid()}.tmp")
    con.execute("CHECKPOINT")
    try:
        cp = subprocess.run(["cp", "--", str(src), str(tmp)], capture_output=True, text=True)
        if cp.returncode != 0:
            raise KerbError(f"{tmp}: cannot write snapshot: {cp.stderr.strip()}")
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, dst)
        _fsync_dir(dst.parent)
    finally:
        if tmp.exists():
            tmp.unlink()
    return dst


def maybe_publish(con: duckdb.DuckDBPyConnection, db_path: str | os.PathLike) -> Path | None:
    """Publish a snapshot after a stage commit when the database is small enough to copy cheaply."""
    try:
        size = os.path.getsize(db_path)
    except OSError:
        return None
    if size > CHEAP_BYTES:
        return None
    return publish_snapshot(con, db_path)


def clean_stale(db_path: str | os.PathLike) -> int:
    """Remove temporary snapshot copies left by a killed batch; returns how many."""
    dst = snapshot_path(db_path)
    n = 0
    for p in dst.parent.glob(f".{dst.name}.*.tmp"):
        try:
            p.unlink()
            n += 1
        except OSError:
            pass
    return n
