"""The Vehicle Energy Dataset (VED, Ann Arbor) CSV layout: GPS and signals in one file.

Columns: ``DayNum, VehId, Trip, Timestamp(ms), Latitude[deg], Longitude[deg],
Vehicle Speed[km/h], ..., Engine RPM[RPM], Fuel Rate[L/hr], HV Battery Current[A],
HV Battery SOC[%], HV Battery Voltage[V], ...``. ``DayNum`` counts days (fractional, so it
carries the time of day) from 2017-11-01; ``Timestamp(ms)`` is the offset from the start of
the trip. A fix's time is therefore the trip's first ``DayNum`` plus its offset (taking the
first ``DayNum`` of the trip is right whether the file repeats the start ``DayNum`` on every
row or advances it). Empty cells are missing values (NULL), never zeros. VED publishes no
time zone; times are stored as if UTC.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pandas as pd

from pipeline.constructs.trace import RawChunk
from pipeline.errors import InputFileError
from pipeline.ingest.textio import CHUNK_ROWS, Source, chunked, csv_with_header, norm_name, source_name

#: Day 0 of ``DayNum``.
VED_EPOCH_US = int(pd.Timestamp("2017-11-01", tz="UTC").value // 1000)

_REQUIRED = {"daynum": "DayNum", "vehid": "VehId", "trip": "Trip", "timestamp(ms)": "Timestamp(ms)",
             "latitude[deg]": "Latitude[deg]", "longitude[deg]": "Longitude[deg]"}
#: VED column (normalised) -> can_signals column.
SIGNAL_COLUMNS = {
    "vehiclespeed[km/h]": "speed_kmh",
    "enginerpm[rpm]": "rpm",
    "fuelrate[l/hr]": "fuel_rate_lph",
    "hvbatterycurrent[a]": "hv_current_a",
    "hvbatterysoc[%]": "soc_pct",
    "hvbatteryvoltage[v]": "hv_voltage_v",
}


def read_ved(source: Source, chunk_rows: int = CHUNK_ROWS) -> Iterator[RawChunk]:
    """Read a VED CSV as chunks: fixes (vehicle per row, trip per row) plus their signals."""
    name = source_name(source)
    header, rows = csv_with_header(source)
    norm = [norm_name(h) for h in header]
    missing = [orig for key, orig in _REQUIRED.items() if key not in norm]
    if missing:
        raise InputFileError(name, f"VED layout but no column {', '.join(missing)}")
    pos = {k: norm.index(k) for k in _REQUIRED}
    sig_pos = {col: norm.index(k) for k, col in SIGNAL_COLUMNS.items() if k in norm}
    width = len(header)
    trip_start: dict[tuple, float] = {}

    for block in chunked(rows, chunk_rows):
        good, bad = [], []
        for line, fields, e in block:
            if fields is None:
                bad.append((line, e, None))
            elif len(fields) != width:
                bad.append((line, f"expected {width} fields, found {len(fields)}", ",".join(fields)[:1000]))
            else:
                good.append((line, fields))
        n = len(good)
        cells = list(zip(*(g[1] for g in good))) if good else [()] * width

        def num(i):
            return pd.to_numeric(pd.Series(cells[i], dtype=object).str.strip().replace("", None),
                                 errors="coerce").to_numpy(dtype=float, copy=True) if n else np.zeros(0)

        def txt(i):
            return np.asarray([c.strip() for c in cells[i]], dtype=object) if n else np.empty(0, dtype=object)

        day = num(pos["daynum"])
        ts = num(pos["timestamp(ms)"])
        veh = txt(pos["vehid"])
        trip = txt(pos["trip"])
        reason = np.full(n, None, dtype=object)
        t_us = np.zeros(n)
        for i in range(n):
            if not np.isfinite(day[i]):
                reason[i] = f"unparseable DayNum {cells[pos['daynum']][i][:30]!r}"
            elif not np.isfinite(ts[i]) or ts[i] < 0:
                reason[i] = f"unparseable Timestamp(ms) {cells[pos['timestamp(ms)']][i][:30]!r}"
            elif veh[i] == "" or trip[i] == "":
                reason[i] = "missing VehId or Trip"
            else:
                start = trip_start.setdefault((veh[i], trip[i]), day[i])
                t_us[i] = VED_EPOCH_US + start * 86_400e6 + ts[i] * 1e3
        sig = pd.DataFrame({col: num(i) for col, i in sig_pos.items()})
        sig_reason = np.full(n, None, dtype=object)
        for col, i in sig_pos.items():
            raw_col = cells[i]
            for j in np.flatnonzero(np.isnan(sig[col].to_numpy())):
                if raw_col[j].strip() != "" and sig_reason[j] is None:
                    sig_reason[j] = f"{header[i]} {raw_col[j][:30]!r} is not a number"
        yield RawChunk(
            row_number=np.fromiter((g[0] for g in good), dtype=np.int64, count=n),
            lat=np.asarray(cells[pos["latitude[deg]"]], dtype=object) if n else np.empty(0, dtype=object),
            lon=np.asarray(cells[pos["longitude[deg]"]], dtype=object) if n else np.empty(0, dtype=object),
            time_us=t_us, time_reason=reason,
            speed_kmh=sig["speed_kmh"].to_numpy() if "speed_kmh" in sig else None,
            vehicle_id=veh, source_trip=trip,
            raw=lambda i, good=good: ",".join(good[i][1])[:1000], bad=bad,
            signals=sig, signal_reason=sig_reason,
        )
