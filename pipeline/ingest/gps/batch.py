"""GPS ingest for many files at once (the nightly's path): parse in parallel, one transaction per batch.

``kerb ingest gps`` writes file by file (:func:`pipeline.ingest.gps.stage.ingest_gps`): each file
is a transaction, a duplicate check against the table and a trip re-split. For a vehicle's
nightly delivery that per-file database work costs more than the parsing. Here, as for CAN
(:mod:`pipeline.ingest.can.batch`):

1. every new file is read and validated on its own (:func:`parse_gps_task`, pure, the per-file
   path's :func:`~pipeline.ingest.gps.stage.parse_chunk`), serially or on Dask workers;
2. the parsed files are written in **one** stage run: their quarantine rows, then all fixes at
   once through one anti-join insert (a fix whose vehicle already has one at that time, in the
   table, in an earlier file of the batch or in an earlier row of its own file, is quarantined
   exactly as the per-file path does), VED signals per file, the ``ingested_files`` rows, and
   one trip re-split over the batch's time window per vehicle.

Rows are the same as file by file (tested), except ``runs``/``run_id`` (one run instead of one
per file) and ``trips.split_reason``: a trip that follows a gap is labelled ``gap`` where the
per-file windows called it ``start`` (as in the CAN batch). A file that cannot be read is
reported in ``errors`` and not marked, so the next run tries it again; the others go on.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from pipeline.dask_pool import results_with_ahead
from pipeline.db import stage_run
from pipeline.errors import KerbError
from pipeline.ingest.files import quarantine_files, record_files
from pipeline.ingest.gps.read import read_gps
from pipeline.ingest.gps.stage import (POINT_COLUMNS, VED_SIGNALS, ChunkRows, ved_signals_to_grid,
                                      merge_windows, parse_chunk, trip_summary)
from pipeline.ingest.trips import GAP_S, resplit_trips
from pipeline.ingest.gps.fixes import MAX_SPEED_MPS, FixValidator
from pipeline.safeio import file_sha256

_DUP_REASON = "duplicate fix (this vehicle already has a fix at this time)"


@dataclass
class ParsedGps(ChunkRows):
    """One GPS file read and validated, not yet written: its chunks' rows together."""

    path: str = ""
    sha256: str = ""


def parse_gps_task(item: tuple[str, str], vehicle, fmt, columns, t0, max_speed_mps):
    """Read and validate one ``(path, sha256)`` (on a worker): a ParsedGps, or the error text."""
    path, sha = item
    validator = FixValidator(max_speed_mps)
    points, bad, sig, vehicles, windows, ok = [], [], [], set(), {}, 0
    try:
        for chunk in read_gps(path, fmt, columns=columns, t0=t0):
            cr = parse_chunk(chunk, validator, vehicle, path, sha)
            points.append(cr.points)
            bad += cr.bad
            ok += cr.ok
            vehicles.update(cr.vehicles)
            merge_windows(windows, cr.windows)
            if cr.signals is not None:
                sig.append(cr.signals)
    except KerbError as e:
        return str(e)
    pts = pd.concat(points, ignore_index=True) if points else pd.DataFrame(columns=POINT_COLUMNS)
    return ParsedGps(points=pts, bad=bad, ok=ok, vehicles=sorted(vehicles), windows=windows,
                     signals=pd.concat(sig, ignore_index=True) if sig else None, path=path, sha256=sha)


def new_files(con, paths, kind: str, out: dict, shas: dict | None = None) -> list[tuple[Path, str]]:
    """``(path, sha256)`` of the files not yet ingested as ``kind`` (first of equal contents).

    Missing files go to ``out["errors"]``, known ones count in
    ``out["files_skipped_as_already_ingested"]``. ``shas``: str(path) -> sha256 the caller
    already computed (the nightly hashes every inbox file first), so no file is read twice.
    """
    shas = shas or {}
    cand, seen = [], set()
    for p in map(Path, paths):
        if not p.is_file():
            out["errors"].append(f"{p}: {'file not found' if not p.exists() else 'not a regular file'}")
            continue
        sha = shas.get(str(p)) or file_sha256(p)
        if sha in seen:
            out["files_skipped_as_already_ingested"] += 1
            continue
        seen.add(sha)
        cand.append((p, sha))
    # One look-up for the whole batch (not one query per file in the single writer).
    known = {r[0] for r in con.execute("SELECT sha256 FROM ingested_files WHERE kind = ? AND list_contains(?, sha256)",
                                        [kind, [sha for _, sha in cand]]).fetchall()} if cand else set()
    out["files_skipped_as_already_ingested"] += sum(sha in known for _, sha in cand)
    return [(p, sha) for p, sha in cand if sha not in known]


def ingest_gps_batch(con, paths, vehicle: str | None = None, fmt: str | None = None, columns: dict | None = None,
                     t0: str | None = None, gap_s: float = GAP_S, max_speed_mps: float = MAX_SPEED_MPS,
                     workers: int = 1, scheduler: str | None = None, parsed: dict | None = None,
                     shas: dict | None = None) -> dict:
    """Ingest many GPS files (see the module docstring).

    Parameters
    ----------
    con : duckdb.DuckDBPyConnection
    paths : list of path
    vehicle, fmt, columns, t0, gap_s, max_speed_mps
        As for :func:`pipeline.ingest.gps.stage.ingest_gps`.
    workers, scheduler
        Dask for the parsing (see :mod:`pipeline.dask_pool`); workers read the files themselves.
    parsed : dict, optional
        sha256 -> :func:`parse_gps_task` result or Dask future of it, submitted ahead by the
        caller (the nightly submits every vehicle's files before writing the first).
    shas : dict, optional
        str(path) -> sha256 already computed by the caller (see :func:`new_files`).

    Returns
    -------
    dict
        ``files, files_ingested, files_skipped_as_already_ingested, rows_ok, rows_bad,
        signal_rows, vehicles, trips, errors``.
    """
    out = {"files": len(paths), "files_ingested": 0, "files_skipped_as_already_ingested": 0, "rows_ok": 0,
           "rows_bad": 0, "signal_rows": 0, "errors": []}
    todo = new_files(con, paths, "gps", out, shas)
    out["vehicles"], out["trips"] = [], trip_summary(con, [])
    if not todo:
        return out
    con.execute("SET enable_progress_bar = false")
    t_parse = time.perf_counter()
    res = results_with_ahead([((str(p), sha), sha) for p, sha in todo], parsed, parse_gps_task, vehicle, fmt,
                             columns, t0, max_speed_mps, workers=workers, scheduler=scheduler, desc="parsing GPS")
    out["parse_s"] = round(time.perf_counter() - t_parse, 3)  # the nightly reports it apart from the writes
    good = []
    for d in res:
        (out["errors"] if isinstance(d, str) else good).append(d)
    if not good:
        return out
    params = {"vehicle": vehicle, "format": fmt, "gap_s": gap_s, "files": [d.path for d in good]}
    with stage_run(con, "ingest.gps", params) as rec:
        # One insert each for the batch's quarantine and ingested_files rows (not one per file).
        quarantine_files(con, [(d.path, d.bad, d.sha256) for d in good], rec.run_id)
        dups = _insert_new_fixes(con, good, rec.run_id)
        windows: dict = {}
        files = []
        for k, d in enumerate(good):
            n_dup = dups.get(k, 0)
            ok, bad = d.ok - n_dup, len(d.bad) + n_dup
            if d.signals is not None:
                out["signal_rows"] += _signals(con, d)
            vid = vehicle if vehicle is not None else (d.vehicles[0] if len(d.vehicles) == 1 else None)
            files.append((d.sha256, d.path, "gps", vid, ok, bad))
            merge_windows(windows, d.windows)
            rec.rows_in += ok + bad
            rec.rows_out += ok
            out["files_ingested"] += 1
            out["rows_ok"] += ok
            out["rows_bad"] += bad
        record_files(con, files, rec.run_id)
        resplit_trips(con, list(windows), gap_s=gap_s, windows=windows)
        rec.message = f"{len(good)} GPS file(s): {rec.rows_out} fixes ok, {rec.rows_in - rec.rows_out} quarantined"
    out["vehicles"] = sorted({v for d in good for v in d.vehicles})
    out["trips"] = trip_summary(con, out["vehicles"])
    return out


def _insert_new_fixes(con, good: list[ParsedGps], run_id) -> dict[int, int]:
    """Insert the batch's fixes in one anti-join; quarantine the duplicates. Returns file index -> count.

    The per-file rule, for all files at once: a fix is a duplicate when its vehicle has a fix at
    that time in the table, in an earlier file, or in an earlier row of the same file.
    """
    staged = pd.concat([d.points.assign(_ord=k) for k, d in enumerate(good)], ignore_index=True)  # noqa: F841
    con.execute(
        """
        CREATE OR REPLACE TEMP TABLE _kerb_gps_batch AS
        SELECT s.*,
               (min(_ord) OVER w < _ord) OR coalesce(min(row_number) OVER (w_file) < row_number, false)
               OR EXISTS (SELECT 1 FROM gps_points o WHERE o.vehicle_id = s.vehicle_id AND o.t = s.t) AS _dup
        FROM staged s
        WINDOW w AS (PARTITION BY vehicle_id, t), w_file AS (PARTITION BY vehicle_id, t, _ord)
        """)
    cols = ", ".join(POINT_COLUMNS)
    con.execute(f"INSERT INTO gps_points ({cols}) SELECT {cols} FROM _kerb_gps_batch WHERE NOT _dup "
                "ORDER BY _ord, row_number")
    rows = con.execute("SELECT _ord, row_number, t, lat, lon, speed_kmh FROM _kerb_gps_batch WHERE _dup "
                       "ORDER BY _ord, row_number").fetchall()
    con.execute("DROP TABLE _kerb_gps_batch")
    by_file: dict[int, list] = {}
    for k, r, t, lat, lon, sp in rows:
        by_file.setdefault(int(k), []).append(
            (int(r), _DUP_REASON, f"{t.isoformat()},{lat},{lon},{'' if sp is None else sp}"))
    quarantine_files(con, [(good[k].path, q, good[k].sha256) for k, q in by_file.items()], run_id)
    return {k: len(q) for k, q in by_file.items()}


def _signals(con, d: ParsedGps) -> int:
    """A VED file's signals onto the 1 Hz grid (the per-file path's staging table and resampling)."""
    con.execute("CREATE OR REPLACE TEMP TABLE _kerb_ved_sig (vehicle_id VARCHAR, t_s DOUBLE, "
                + ", ".join(f"{c} DOUBLE" for c in VED_SIGNALS) + ")")
    try:
        con.from_df(d.signals).insert_into("_kerb_ved_sig")
        return ved_signals_to_grid(con, d.sha256)
    finally:
        con.execute("DROP TABLE IF EXISTS _kerb_ved_sig")
