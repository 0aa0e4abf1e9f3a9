"""GPS readers: CSV, GPX, Parquet, SUMO FCD XML and the VED CSV layout, auto-detected.

Every reader yields :class:`~pipeline.constructs.trace.RawChunk` objects of bounded size,
so a big file streams through; validation happens afterwards in one place
(:mod:`pipeline.ingest.gps.fixes`). Readers accept a path or a binary file object.
"""

from __future__ import annotations

import csv
import io
import re
from collections.abc import Iterator
from pathlib import Path
import struct

import numpy as np
import pandas as pd

from pipeline.constructs.trace import RawChunk
from pipeline.errors import InputFileError, KerbError
from pipeline.ingest import textio
from pipeline.ingest.gps.fcd import read_fcd
from pipeline.ingest.gps.ved import read_ved
from pipeline.ingest.textio import (CHUNK_ROWS, OVERLONG, Source, bad_line_reason, check_header_width, head_bytes,
                                    norm_name, open_binary, sniff_delimiter, source_name)
from pipeline.safeio import open_input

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
    if head_bytes(source, 4, lines=False) == b"PAR1":  # binary: its first "line" may be over the line cap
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
        return read_ved(source, chunk_rows)
    if fmt == "gpx":
        return read_gpx(source)
    if fmt == "parquet":
        return read_parquet(source, columns, chunk_rows)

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
    """Plain GPS CSV: one fix per row; times ISO-8601 or epoch s/ms/us.

    Parsed by pyarrow's streaming CSV reader (fast, bounded memory), every column as raw
    bytes so no value can fail the file; rows with the wrong number of fields come back
    through pyarrow's invalid-row handler and become quarantine rows. Row numbers are
    records counted from the header (= line numbers unless a quoted value spans lines).
    Blank lines are not data and are not counted.
    """
    # pyarrow: start-up time; only its file formats need it
    import pyarrow as pa
    import pyarrow.csv as pacsv

    name = source_name(source)
    with open_binary(source) as fb:
        try:
            first = fb.readline()
        except (OSError, EOFError) as e:
            raise InputFileError(name, f"cannot read: {e}") from None
        if first.startswith(OVERLONG):
            raise InputFileError(name, f"header line longer than {textio.LIMITS.max_line_bytes} bytes; not a GPS CSV")
        line = first.decode("utf-8-sig", errors="replace").rstrip("\r\n")
        if not line.strip():
            raise InputFileError(name, "empty file (no header line)")
        delim = sniff_delimiter(line)
        try:
            header = next(csv.reader([line.replace("\r", "").replace("\x00", "")], delimiter=delim))
        except (csv.Error, StopIteration) as e:
            raise InputFileError(name, f"unreadable header line: {e}") from None
        check_header_width(name, len(header))
        cols = resolve_columns(header, columns, name)
        width = len(header)
        names = [f"c{i}" for i in range(width)]
        invalid: dict[int, tuple[str, str]] = {}

        def on_invalid(row):
            invalid[row.number] = (bad_line_reason(row.text, f"expected {width} fields, found {row.actual_columns}"),
                                   row.text[:1000])
            return "skip"

        try:
            reader = pacsv.open_csv(
                fb,
                # a block holds at least one whole (capped) line: a long line is one quarantined row
                read_options=pacsv.ReadOptions(column_names=names, use_threads=False,
                                               block_size=max(textio.LIMITS.max_line_bytes + 4096,
                                                              min(1 << 23, chunk_rows * 48))),
                parse_options=pacsv.ParseOptions(delimiter=delim, invalid_row_handler=on_invalid,
                                                 ignore_empty_lines=False, newlines_in_values=True),
                convert_options=pacsv.ConvertOptions(column_types={c: pa.binary() for c in names},
                                                     strings_can_be_null=False, quoted_strings_can_be_null=False),
            )
        except (pa.ArrowException, OSError, EOFError) as e:
            if isinstance(e, pa.ArrowInvalid) and "Empty CSV file" in str(e):
                return
            raise InputFileError(name, f"not a readable CSV file: {str(e).splitlines()[0]}") from None
        cursor = 0  # record number (from the first data row) of the last row handed out
        while True:
            try:
                batch = reader.read_next_batch()
            except StopIteration:
                break
            except (pa.ArrowException, OSError, EOFError) as e:
                raise InputFileError(name, f"CSV read failed after row {cursor + 1}: {str(e).splitlines()[0]}") from None
            n = batch.num_rows
            numbers = np.empty(n, dtype=np.int64)
            bad = []
            k = 0
            while k < n:
                cursor += 1
                if cursor in invalid:
                    reason, text = invalid.pop(cursor)
                    bad.append((cursor + 1, reason, text))
                    continue
                numbers[k] = cursor + 1
                k += 1
            yield _batch_to_chunk(batch, numbers, bad, cols, width)
        rest = [(num + 1, r, t) for num, (r, t) in sorted(invalid.items())]
        if rest:
            yield _batch_to_chunk(None, np.empty(0, dtype=np.int64), rest, cols, width)


def _text_column(arr) -> np.ndarray:
    """A binary Arrow column -> numpy object array of str (bad UTF-8 replaced, never fatal)."""
    # pyarrow: start-up time; only its file formats need it
    import pyarrow as pa

    try:
        return arr.cast(pa.string()).to_numpy(zero_copy_only=False)
    except pa.ArrowInvalid:
        return np.asarray([b.decode("utf-8", errors="replace") for b in arr.to_pylist()], dtype=object)


def _batch_to_chunk(batch, numbers: np.ndarray, bad: list, cols: dict[str, int], width: int) -> RawChunk:
    if batch is None or batch.num_rows == 0:
        empty = np.empty(0, dtype=object)
        return RawChunk(row_number=numbers[:0], time=empty, lat=empty, lon=empty,
                        speed_kmh=empty if ("speed_kmh" in cols or "speed_mps" in cols) else None,
                        vehicle_id=empty if "vehicle" in cols else None, raw=lambda i: "", bad=bad)
    # pyarrow: start-up time; only its file formats need it
    import pyarrow.compute as pc

    blank = None
    for i in range(width):
        e = pc.equal(pc.binary_length(batch.column(i)), 0)
        blank = e if blank is None else pc.and_(blank, e)
    keep = np.flatnonzero(~blank.to_numpy(zero_copy_only=False))
    if keep.size < batch.num_rows:
        # pyarrow: start-up time; only its file formats need it
        import pyarrow as pa

        batch = batch.take(pa.array(keep))
        numbers = numbers[keep]
    text = {role: _text_column(batch.column(i)) for role, i in cols.items()}
    speed = text.get("speed_kmh", text.get("speed_mps"))

    def raw(i, batch=batch):
        return ",".join(_text_column(batch.column(c).slice(i, 1))[0] for c in range(width))[:1000]

    return RawChunk(row_number=numbers, time=text["time"], lat=text["lat"], lon=text["lon"], speed_kmh=speed,
                    speed_factor=1.0 if "speed_kmh" in cols else 3.6, vehicle_id=text.get("vehicle"),
                    raw=raw, bad=bad)


#: GPX is parsed as one document (gpxpy): its size is capped well below the streaming formats'.
GPX_MAX_BYTES = 128 * 1024 ** 2


def read_gpx(source: Source) -> Iterator[RawChunk]:
    """GPX 1.0/1.1 through gpxpy: track points, then route points (speed in m/s)."""
    # gpxpy: only GPX files need it
    import gpxpy
    import gpxpy.gpx

    name = source_name(source)
    try:
        with open_binary(source, lines=False) as f:  # a DOM parser: the whole file, so a smaller cap
            text = f.read(GPX_MAX_BYTES + 1)
        if len(text) > GPX_MAX_BYTES:
            raise InputFileError(name, f"GPX over {GPX_MAX_BYTES} bytes (split it, or convert it to CSV)")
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


#: Largest Parquet footer (schema + row-group metadata) read: a GPS file's is a few kB.
PARQUET_MAX_FOOTER = 16 * 1024 ** 2


def check_parquet_bounds(f, name: str) -> None:
    """Refuse a Parquet file whose size or footer is over the caps, from its last 8 bytes only
    (4-byte footer length, ``PAR1``), so a crafted footer is never decoded."""
    try:
        end = f.seek(0, io.SEEK_END)
        if end > textio.LIMITS.max_decompressed_bytes:
            raise InputFileError(name, f"{end} bytes, over the per-file cap of {textio.LIMITS.max_decompressed_bytes} "
                                       "([ingest] max_decompressed_mb)")
        if end < 12:
            raise InputFileError(name, "not a readable Parquet file: shorter than its magic and footer")
        f.seek(end - 8)
        tail = f.read(8)
        f.seek(0)
    except OSError as e:
        raise InputFileError(name, f"cannot read: {e}") from None
    n = struct.unpack("<I", tail[:4])[0]
    if tail[4:] != b"PAR1":
        raise InputFileError(name, "not a readable Parquet file: no PAR1 magic at its end")
    if n > PARQUET_MAX_FOOTER:
        raise InputFileError(name, f"Parquet footer is {n} bytes (at most {PARQUET_MAX_FOOTER}): "
                                   "schema too wide or too many row groups; not a GPS file")


def read_parquet(source: Source, columns: dict | None = None, chunk_rows: int = CHUNK_ROWS) -> Iterator[RawChunk]:
    """Parquet with the same column names as CSV, read in record batches."""
    name = source_name(source)
    if isinstance(source, (str, Path)) or hasattr(source, "__fspath__"):
        fh, _ = open_input(source)  # a FIFO or device is refused before any read
        with fh:
            yield from _read_parquet(fh, name, columns, chunk_rows)
    else:
        yield from _read_parquet(source, name, columns, chunk_rows)


def _read_parquet(source, name: str, columns: dict | None, chunk_rows: int) -> Iterator[RawChunk]:
    # pyarrow: start-up time; only its file formats need it
    import pyarrow as pa
    import pyarrow.parquet as pq

    check_parquet_bounds(source, name)
    try:
        pf = pq.ParquetFile(source)
    except (pa.ArrowException, OSError, ValueError) as e:
        raise InputFileError(name, f"not a readable Parquet file: {str(e).splitlines()[0]}") from None
    # the schema width and the declared data size, from the footer, before any data page is read
    check_header_width(name, pf.metadata.num_columns)
    size = sum(pf.metadata.row_group(i).total_byte_size for i in range(pf.metadata.num_row_groups))
    if size > textio.LIMITS.max_decompressed_bytes:
        raise InputFileError(name, f"Parquet data is {size} bytes uncompressed, over the per-file cap of "
                                   f"{textio.LIMITS.max_decompressed_bytes} ([ingest] max_decompressed_mb)")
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
