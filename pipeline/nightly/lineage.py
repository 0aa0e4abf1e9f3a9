"""Lineage: which input files a schedule row or an export file came from.

``schedules.run_id`` (written by the plan stage) names the plan run; :func:`record_plan_lineage`
links that run to the content hashes of every input file behind it (the vehicle's GPS / CAN /
OBD files, the pedestrian-density files, the OSM extract). An export gets the same list in a
sidecar ``FILE.lineage.json`` written beside it (temporary name, then rename).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import duckdb
import pandas as pd

from pipeline.db import insert_frame
from pipeline.safeio import write_atomic


def input_files(con: duckdb.DuckDBPyConnection, vehicle: str) -> list[tuple[str, str, str]]:
    """``(sha256, kind, path)`` of the ingested files behind ``vehicle``'s results, sorted."""
    return [tuple(r) for r in con.execute(
        "SELECT sha256, kind, path FROM ingested_files WHERE vehicle_id = ? OR kind = 'density' "
        "ORDER BY kind, sha256", [vehicle]).fetchall()]


def schedule_runs(con: duckdb.DuckDBPyConnection, vehicle: str, problem: str | None = None) -> list[int]:
    """Distinct plan run ids of ``vehicle``'s schedule rows (optionally one problem)."""
    q = "SELECT DISTINCT run_id FROM schedules WHERE vehicle_id = ? AND run_id IS NOT NULL"
    args: list = [vehicle]
    if problem:
        q += " AND problem = ?"
        args.append(problem)
    return [r[0] for r in con.execute(q + " ORDER BY run_id", args).fetchall()]


def record_plan_lineage(con: duckdb.DuckDBPyConnection, vehicle: str, osm_sha256: str | None) -> int:
    """Link every plan run behind ``vehicle``'s schedules to its input files (call in a stage_run).

    Returns
    -------
    int
        Lineage rows written (rows already present are kept, not duplicated).
    """
    files = [(sha, kind) for sha, kind, _ in input_files(con, vehicle)]
    if osm_sha256:
        files.append((osm_sha256, "osm"))
    runs = schedule_runs(con, vehicle)
    if not runs or not files:
        return 0
    # One statement for all (run, file) pairs: a fleet's vehicle has hundreds of daily files.
    rows = pd.DataFrame([(r, vehicle, sha, kind) for r in runs for sha, kind in files],
                        columns=["run_id", "vehicle_id", "input_sha256", "input_kind"]).drop_duplicates()
    return insert_frame(con, "lineage", rows, ["run_id", "vehicle_id", "input_sha256", "input_kind"],
                        "run_id, vehicle_id, input_sha256, input_kind", verb="INSERT OR IGNORE")


def lineage_of_run(con: duckdb.DuckDBPyConnection, run_id: int) -> list[dict]:
    """The input files recorded for ``run_id``."""
    rows = con.execute(
        "SELECT l.input_kind, l.input_sha256, f.path FROM lineage l LEFT JOIN ingested_files f "
        "ON f.sha256 = l.input_sha256 AND f.kind = l.input_kind WHERE l.run_id = ? ORDER BY 1, 2", [run_id]).fetchall()
    return [{"kind": k, "sha256": s, "path": p} for k, s, p in rows]


def sidecar_path(export_path: str | os.PathLike) -> Path:
    """``exports/car1.expected.json`` -> ``exports/car1.expected.json.lineage.json``."""
    p = Path(export_path)
    return p.with_name(p.name + ".lineage.json")


def write_sidecar(export_path: str | os.PathLike, payload: dict) -> Path:
    """Write the lineage sidecar of an export atomically (temporary name, fsync, rename)."""
    dst = sidecar_path(export_path)
    data = (json.dumps(payload, indent=2, sort_keys=True, default=str) + "\n").encode()
    return write_atomic(dst, data, owned_magic=b"{")  # mkstemp + rename, never through a symlink
