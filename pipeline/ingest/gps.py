"""GPS readers: CSV, GPX, Parquet, SUMO FCD XML and the VED CSV layout, auto-detected.

Every reader yields :class:`~pipeline.constructs.ingest.RawChunk` objects of bounded size,
so a big file streams through; validation happens afterwards in one place
(:mod:`pipeline.ingest.validate`). Readers accept a path or a binary file object.
"""

from __future__ import annotations

import io
import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.constructs.ingest import RawChunk
from pipeline.errors import InputFileError, KerbError
from pipeline.ingest.textio import CHUNK_ROWS, Source, chunked, head_bytes, iter_csv_rows, norm_name, source_name

FORMATS = ("csv", "gpx", "parquet", "fcd", "ved")

#: Recognised CSV/Parquet column names (normalised by :func:`norm_name`).
COLUMN_NAMES = {
    "lat": ("lat", "latitude", "latdeg", "latitudedeg", "latitude[deg]", "lat[deg]", "y"),
    "lon": ("lon", "lng", "long", "longitude", "londeg", "longitudedeg", "longitude[deg]", "lon[deg]", "x"),
    "time": ("time", "timestamp", "t", "datetime", "date", "utc", "epoch", "unixtime", "unixtimes",
             "times", "timeutc", "gpstime", "timestamputc", "timeiso"),
    "speed_kmh": ("speedkmh", "speedkph", "speed(km/h)", "speed[km/h]", "vehiclespeed[km/h]", "kmh", "kph"),
    "speed_mps": ("speed", "speedmps", "speedms", "speed(m/s)", "speed[m/s]", "mps"),
    "vehicle": ("vehicleid", "vehicle", "vehid", "deviceid", "device", "carid"),
}
VED_MARKERS = ("daynum", "vehid", "timestamp(ms)")


def detect_format(source: Source) -> str:
    """Tell the format from the name, then from the first bytes.

    Raises
    ------
    InputFileError
        Empty file, or nothing recognisable.
    """
    head = head_bytes(source, 8192)
    if not head.strip():
        raise InputFileError(source_name(source), "empty file")
    if head[:4] == b"PAR1":
        return "parquet"
    text = head.decode("utf-8", errors="replace").lstrip("\ufeff \r\n\t")
    if text.startswith("<") or text.startswith("<?xml"):
        if "<gpx" in text:
            return "gpx"
        if "<fcd-export" in text:
            return "fcd"
        raise InputFileError(source_name(source), "XML but neither GPX nor SUMO FCD (<fcd-export>)")
    first = text.splitlines()[0] if text else ""
    names = {norm_name(c) for c in re.split(r"[,;\t|]", first)}
    if all(m in names for m in VED_MARKERS):
        return "ved"
    return "csv"


def read_gps(source: Source, fmt: str | None = None, columns: dict | None = None,
             t0: str | None = None, chunk_rows: int = CHUNK_ROWS) -> Iterator[RawChunk]:
    """Read a GPS file as chunks of raw rows.

    Parameters
    ----------
    source : path or binary file object
    fmt : {'csv', 'gpx', 'parquet', 'fcd', 'ved'}, optional
        Forced format; detected when None.
    columns : dict, optional
        For CSV/Parquet: ``{"time": NAME, "lat": NAME, "lon": NAME, "speed_kmh"|"speed_mps": NAME,
        "vehicle": NAME}`` when the names are not recognised.
    t0 : str, optional
        FCD only: ISO time of simulation second 0 (default 2020-01-01T00:00:00Z).
    chunk_rows : int
        Rows per chunk.
    """
    fmt = fmt or detect_format(source)
    if fmt not in FORMATS:
        raise KerbError(f"--format {fmt!r}: expected one of {', '.join(FORMATS)}")
    if fmt == "csv":
        return read_csv(source, columns, chunk_rows)
    if fmt == "ved":
        from pipeline.ingest.ved import read_ved

        return read_ved(source, chunk_rows)
    if fmt == "gpx":
        return read_gpx(source)
    if fmt == "parquet":
        return read_parquet(source, columns, chunk_rows)
    from pipeline.ingest.fcd import read_fcd

    return read_fcd(source, t0, chunk_rows)


def resolve_columns(names: list[str], columns: dict | None, where: str) -> dict[str, int]:
    """Map the roles time/lat/lon/speed/vehicle to column positions."""
    norm = [norm_name(n) for n in names]
    out: dict[str, int] = {}
    for role, given in (columns or {}).items():
        if role not in COLUMN_NAMES:
            raise KerbError(f"column mapping: unknown role {role!r} (use {', '.join(COLUMN_NAMES)})")
        if given not in names:
            raise InputFileError(where, f"mapped column {given!r} for {role} not in header {names}")
        out[role] = names.index(given)
    for role, candidates in COLUMN_NAMES.items():
        if role in out:
            continue
        for c in candidates:
            if c in norm:
                out[role] = norm.index(c)
                break
    if "speed_kmh" in out:
        out.pop("speed_mps", None)
    missing = [r for r in ("time", "lat", "lon") if r not in out]
    if missing:
        raise InputFileError(where, f"no {'/'.join(missing)} column in header {names[:12]} "
                                    "(name them lat/lon/time or pass a column mapping)")
    return out


def read_csv(source: Source, columns: dict | None = None, chunk_rows: int = CHUNK_ROWS) -> Iterator[RawChunk]:
    """Plain GPS CSV: one fix per row; times ISO-8601 or epoch s/ms/us."""
    rows = iter_csv_rows(source)
    try:
        _, header, err = next(rows)
    except StopIteration:
        raise InputFileError(source_name(source), "empty file") from None
    if header is None:
        raise InputFileError(source_name(source), f"unreadable header: {err}")
    cols = resolve_columns(header, columns, source_name(source))
    width = len(header)
    for block in chunked(rows, chunk_rows):
        yield _rows_to_chunk(block, width, cols)


def _rows_to_chunk(block, width: int, cols: dict[str, int]) -> RawChunk:
    good, bad = [], []
    for line, fields, err in block:
        if fields is None:
            bad.append((line, err, None))
        elif len(fields) != width:
            bad.append((line, f"expected {width} fields, found {len(fields)}", ",".join(fields)[:1000]))
        else:
            good.append((line, fields))
    rown = np.fromiter((g[0] for g in good), dtype=np.int64, count=len(good))
    cells = list(zip(*(g[1] for g in good))) if good else [()] * width

    def col(role):
        return np.asarray(cells[cols[role]], dtype=object) if role in cols and good else (
            np.empty(0, dtype=object) if role in cols else None)

    speed = col("speed_kmh") if "speed_kmh" in cols else col("speed_mps")
    return RawChunk(
        row_number=rown, time=col("time"), lat=col("lat"), lon=col("lon"),
        speed_kmh=speed, speed_factor=1.0 if "speed_kmh" in cols else 3.6,
        vehicle_id=col("vehicle"), raw=lambda i: ",".join(good[i][1])[:1000], bad=bad,
    )


def read_gpx(source: Source) -> Iterator[RawChunk]:
    """GPX 1.0/1.1 through gpxpy: track points, then route points (speed in m/s)."""
    import gpxpy
    import gpxpy.gpx

    name = source_name(source)
    try:
        if isinstance(source, io.IOBase):
            text = source.read()
        else:
            text = Path(source).read_bytes()
        gpx = gpxpy.parse(text.decode("utf-8", errors="replace") if isinstance(text, bytes) else text)
    except (gpxpy.gpx.GPXException, ValueError, TypeError, AttributeError, KeyError, IndexError) as e:
        raise InputFileError(name, f"not a readable GPX file: {str(e).splitlines()[0] if str(e) else type(e).__name__}") from None
    pts = [p for trk in gpx.tracks for seg in trk.segments for p in seg.points]
    pts += [p for rte in gpx.routes for p in rte.points]
    if not pts and gpx.waypoints:
        pts = list(gpx.waypoints)
    times = [None if p.time is None else p.time.isoformat() for p in pts]
    speeds = [None if getattr(p, "speed", None) is None else p.speed for p in pts]
    yield RawChunk(
        row_number=np.arange(1, len(pts) + 1, dtype=np.int64),
        time=np.asarray(times, dtype=object),
        lat=np.asarray([p.latitude for p in pts], dtype=object),
        lon=np.asarray([p.longitude for p in pts], dtype=object),
        speed_kmh=np.asarray(speeds, dtype=object), speed_factor=3.6,
        raw=lambda i: f"lat={pts[i].latitude} lon={pts[i].longitude} time={times[i]} speed={speeds[i]}",
    )


def read_parquet(source: Source, columns: dict | None = None, chunk_rows: int = CHUNK_ROWS) -> Iterator[RawChunk]:
    """Parquet with the same column names as CSV, read in record batches."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    name = source_name(source)
    try:
        pf = pq.ParquetFile(source)
    except (pa.ArrowException, OSError, ValueError) as e:
        raise InputFileError(name, f"not a readable Parquet file: {str(e).splitlines()[0]}") from None
    names = pf.schema_arrow.names
    cols = resolve_columns(names, columns, name)
    start = 1
    try:
        for batch in pf.iter_batches(batch_size=chunk_rows):
            df = batch.to_pandas()
            n = len(df)

            def col(role, df=df):
                if role not in cols:
                    return None
                s = df.iloc[:, cols[role]]
                if pd.api.types.is_datetime64_any_dtype(s):
                    s = s.dt.tz_localize("UTC") if s.dt.tz is None else s
                    return np.asarray([None if pd.isna(v) else v.isoformat() for v in s], dtype=object)
                return s.to_numpy(dtype=object)

            speed = col("speed_kmh") if "speed_kmh" in cols else col("speed_mps")
            yield RawChunk(
                row_number=np.arange(start, start + n, dtype=np.int64), time=col("time"),
                lat=col("lat"), lon=col("lon"), speed_kmh=speed,
                speed_factor=1.0 if "speed_kmh" in cols else 3.6, vehicle_id=col("vehicle"),
                raw=lambda i, df=df: ",".join(str(v) for v in df.iloc[i].tolist())[:1000],
            )
            start += n
    except (pa.ArrowException, OSError) as e:
        raise InputFileError(name, f"Parquet read failed after row {start - 1}: {str(e).splitlines()[0]}") from None
