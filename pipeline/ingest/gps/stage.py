"""GPS ingest: read -> validate -> ``gps_points`` (+ VED signals -> ``can_signals``) -> trips."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import duckdb
import numpy as np
import pandas as pd

from pipeline.constructs.trace import FileResult, RawChunk
from pipeline.errors import InputFileError, KerbError
from pipeline.ingest.files import quarantine
from pipeline.ingest.gps.read import FORMATS, read_gps
from pipeline.ingest.resample import insert_grid, to_grid
from pipeline.ingest.per_file import ingest_files
from pipeline.ingest.timestamps import parse_times
from pipeline.ingest.trips import GAP_S, resplit_trips
from pipeline.ingest.gps.fixes import MAX_SPEED_MPS, FixValidator, check_values
from pipeline.progress import track

#: VED signal columns staged for resampling.
VED_SIGNALS = ("speed_kmh", "rpm", "fuel_rate_lph", "hv_current_a", "soc_pct", "hv_voltage_v")


def ingest_gps(con, paths, vehicle: str | None = None, fmt: str | None = None, columns: dict | None = None,
               t0: str | None = None, gap_s: float = GAP_S, max_speed_mps: float = MAX_SPEED_MPS) -> dict:
    """``kerb ingest gps``: ingest GPS files (each file one transaction), then report.

    Parameters
    ----------
    con : duckdb.DuckDBPyConnection
    paths : list of path
    vehicle : str, optional
        Vehicle of rows whose file does not name one (required for CSV without a vehicle
        column, GPX, Parquet without one).
    fmt : str, optional
        Force a format (csv, gpx, parquet, fcd, ved).
    columns : dict, optional
        Column mapping for CSV/Parquet (role -> column name).
    t0 : str, optional
        FCD time origin.
    gap_s : float
        Trip gap.
    max_speed_mps : float
        Jump threshold.

    Returns
    -------
    dict
        See :func:`pipeline.ingest.per_file.ingest_files`, plus ``vehicles`` and ``trips``.
    """
    if fmt is not None and fmt not in FORMATS:
        raise KerbError(f"--format {fmt!r}: expected one of {', '.join(FORMATS)}")
    touched: set = set()

    def load(con, path, sha, run_id):
        fr = load_gps_file(con, path, sha, run_id, vehicle=vehicle, fmt=fmt, columns=columns, t0=t0,
                           max_speed_mps=max_speed_mps)
        resplit_trips(con, list(fr.windows), gap_s=gap_s, windows=fr.windows)
        touched.update(fr.vehicles)
        return fr

    out = ingest_files(con, paths, "gps", load, {"vehicle": vehicle, "format": fmt, "gap_s": gap_s}, vehicle)
    out["vehicles"] = sorted(touched)
    out["trips"] = trip_summary(con, touched)
    return out


def trip_summary(con, vehicles) -> dict:
    """Trips, short trips and unmatched trips of these vehicles."""
    if not vehicles:
        return {"trips": 0, "short": 0, "unmatched": 0}
    n, s, u = con.execute(
        "SELECT count(*), count(*) FILTER (WHERE short), count(*) FILTER (WHERE NOT matched) FROM trips "
        "WHERE list_contains(?, vehicle_id)", [sorted(vehicles)]).fetchone()
    return {"trips": int(n), "short": int(s), "unmatched": int(u)}


def validate_chunk(chunk: RawChunk, validator: FixValidator, default_vehicle: str | None, name: str):
    """Parse and check one chunk; returns (t_us, lat, lon, speed_kmh, vehicle, reasons)."""
    n = len(chunk)
    if chunk.time_us is not None:
        t_us = np.round(chunk.time_us).astype(np.int64)
        reasons = np.asarray(chunk.time_reason, dtype=object).copy()
    else:
        t_us, reasons = parse_times(chunk.time)
    lat, lon, speed, vreason = check_values(chunk.lat, chunk.lon, chunk.speed_kmh, chunk.speed_factor)
    take = (reasons == None) & (vreason != None)  # noqa: E711
    reasons[take] = vreason[take]
    if chunk.signal_reason is not None:
        take = (reasons == None) & (chunk.signal_reason != None)  # noqa: E711
        reasons[take] = chunk.signal_reason[take]
    if chunk.vehicle_id is None:
        if default_vehicle is None:
            raise InputFileError(name, "the file names no vehicle: pass --vehicle")
        veh = np.full(n, default_vehicle, dtype=object)
    else:
        vs = pd.Series(chunk.vehicle_id, dtype=object)
        vs = vs.map(lambda v: None if v is None or (isinstance(v, float) and np.isnan(v)) else str(v).strip())
        veh = vs.to_numpy(dtype=object, copy=True)
        unnamed = pd.isna(veh) | (veh == "")
        veh[unnamed] = default_vehicle
        missing = unnamed & (reasons == None) if default_vehicle is None else np.zeros(n, dtype=bool)  # noqa: E711
        reasons[missing] = "missing vehicle id (and no --vehicle given)"
    if chunk.source_trip is None:
        keys = veh
    else:
        keys = (pd.Series(veh, dtype=object).astype(str) + "\x1f"
                + pd.Series(chunk.source_trip, dtype=object).astype(str)).to_numpy(dtype=object)
    validator.check(keys, t_us, lat, lon, chunk.row_number, reasons)
    return t_us, lat, lon, speed, veh, reasons


@dataclass
class ChunkRows:
    """One chunk read and checked, ready to write (:func:`parse_chunk`)."""

    points: pd.DataFrame
    bad: list
    ok: int
    vehicles: list
    windows: dict
    signals: pd.DataFrame | None


def merge_windows(windows: dict, more: dict) -> None:
    """Widen ``windows`` (vehicle -> (first, last) epoch microseconds) by ``more``."""
    for v, (a, b) in more.items():
        w = windows.get(v)
        windows[v] = (a, b) if w is None else (min(w[0], a), max(w[1], b))


def parse_chunk(chunk: RawChunk, validator: FixValidator, vehicle: str | None, name: str, sha: str) -> ChunkRows:
    """Validate one chunk: its ``gps_points`` rows (in-chunk duplicates out), quarantine rows, VED signals.

    Pure (no database); the validator carries the jump check across chunks of a file.
    """
    t_us, lat, lon, speed, veh, reasons = validate_chunk(chunk, validator, vehicle, name)
    good = reasons == None  # noqa: E711
    df = pd.DataFrame({
        "vehicle_id": veh[good], "t": pd.to_datetime(t_us[good], unit="us", utc=True),
        "lat": lat[good], "lon": lon[good], "speed_kmh": speed[good], "trip_id": None,
        "file_sha256": sha, "row_number": chunk.row_number[good],
        "source_trip": (chunk.source_trip[good] if chunk.source_trip is not None else None),
        "_i": np.flatnonzero(good),
    })
    dup = df.duplicated(["vehicle_id", "t"], keep="first").to_numpy()
    for i in df["_i"].to_numpy()[dup]:
        reasons[i] = "duplicate fix (same vehicle and time as an earlier row of this file)"
    good = reasons == None  # noqa: E711
    rows = list(chunk.bad) + [(int(chunk.row_number[i]), reasons[i], chunk.raw(i)) for i in np.flatnonzero(~good)]
    windows: dict = {}
    sdf = None
    if good.any():
        span = pd.DataFrame({"v": veh[good], "t": t_us[good]}).groupby("v")["t"].agg(["min", "max"])
        merge_windows(windows, {v: (int(a), int(b)) for v, (a, b) in span.iterrows()})
        if chunk.signals is not None:
            sig = chunk.signals.loc[good].reset_index(drop=True)
            sdf = pd.DataFrame({"vehicle_id": veh[good], "t_s": t_us[good] / 1e6,
                                **{c: (sig[c].to_numpy() if c in sig else np.nan) for c in VED_SIGNALS}})
    return ChunkRows(df.loc[~dup, POINT_COLUMNS], rows, int(good.sum()), veh[good].tolist(), windows, sdf)


def load_gps_file(con, source, sha: str, run_id: int | None, vehicle: str | None = None, fmt: str | None = None,
                  columns: dict | None = None, t0: str | None = None,
                  max_speed_mps: float = MAX_SPEED_MPS) -> FileResult:
    """Read, validate and store one GPS file (inside the caller's transaction; no trips)."""
    name = str(source)
    validator = FixValidator(max_speed_mps)
    ok = bad = 0
    vehicles: set = set()
    windows: dict = {}
    has_signals = False
    con.execute("CREATE OR REPLACE TEMP TABLE _kerb_ved_sig (vehicle_id VARCHAR, t_s DOUBLE, "
                + ", ".join(f"{c} DOUBLE" for c in VED_SIGNALS) + ")")
    try:
        for chunk in track(read_gps(source, fmt, columns=columns, t0=t0), f"{Path(name).name}"):
            cr = parse_chunk(chunk, validator, vehicle, name, sha)
            if len(cr.points):
                # from_df().insert_into: a registered frame scanned inside an open transaction stays
                # alive until the commit; a relation's does not (memory stays flat over chunks).
                con.from_df(cr.points).insert_into("gps_points")
            quarantine(con, name, cr.bad, sha, run_id)
            ok += cr.ok
            bad += len(cr.bad)
            vehicles.update(cr.vehicles)
            merge_windows(windows, cr.windows)
            if cr.signals is not None:
                has_signals = True
                con.from_df(cr.signals).insert_into("_kerb_ved_sig")
        n_dup = _drop_duplicates_of_earlier_fixes(con, name, sha, run_id)
        ok -= n_dup
        bad += n_dup
        extra = {}
        if has_signals:
            extra["signal_rows"] = ved_signals_to_grid(con, sha)
    finally:
        try:
            con.execute("DROP TABLE IF EXISTS _kerb_ved_sig")
        except duckdb.Error:
            pass  # the transaction already failed: the rollback drops it, keep the first error
    return FileResult(path=name, sha256=sha, kind="gps", rows_ok=ok, rows_bad=bad,
                      vehicles=sorted(vehicles), extra=extra, windows=windows)


POINT_COLUMNS = ["vehicle_id", "t", "lat", "lon", "speed_kmh", "trip_id", "file_sha256", "row_number", "source_trip"]


def _drop_duplicates_of_earlier_fixes(con, name: str, sha: str, run_id) -> int:
    """Quarantine this file's fixes whose vehicle already has a fix at that time.

    The earlier fix is from another file, or from an earlier row of this file in another
    chunk or stream (in-chunk duplicates are caught before the insert). Done once per file,
    set-based, after its rows are in.
    """
    dups = con.execute(
        """
        SELECT n.row_number, n.t, n.lat, n.lon, n.speed_kmh FROM gps_points n
        WHERE n.file_sha256 = ? AND EXISTS (
            SELECT 1 FROM gps_points o WHERE o.vehicle_id = n.vehicle_id AND o.t = n.t
              AND (o.file_sha256 IS DISTINCT FROM n.file_sha256 OR o.row_number < n.row_number))
        ORDER BY n.row_number
        """, [sha]).fetchall()
    if not dups:
        return 0
    con.execute("DELETE FROM gps_points WHERE file_sha256 = ? AND list_contains(?, row_number)",
                [sha, [int(d[0]) for d in dups]])
    quarantine(con, name, [(int(r), "duplicate fix (this vehicle already has a fix at this time)",
                            f"{t.isoformat()},{lat},{lon},{'' if sp is None else sp}") for r, t, lat, lon, sp in dups],
               sha, run_id)
    return len(dups)


def ved_signals_to_grid(con, sha: str) -> int:
    """Resample the staged VED signals per vehicle onto the 1 Hz grid -> can_signals."""
    n = 0
    for (veh,) in con.execute("SELECT DISTINCT vehicle_id FROM _kerb_ved_sig ORDER BY 1").fetchall():
        df = con.execute("SELECT * FROM _kerb_ved_sig WHERE vehicle_id = ? ORDER BY t_s", [veh]).df()
        t = df["t_s"].to_numpy()
        grid = to_grid({c: (t, df[c].to_numpy(dtype=float)) for c in VED_SIGNALS}, max_gap_s=2.0)
        n += insert_grid(con, grid, veh, sha, "ved")[0]
    return n
