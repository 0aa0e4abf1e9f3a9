"""SUMO floating-car data (``--fcd-output``) with geographic coordinates.

``<fcd-export><timestep time="S"><vehicle id=".." x=".." y=".." speed=".."/></timestep>``.
Only geo output is usable here: SUMO writes lon/lat into ``x``/``y`` when run with
``--fcd-output.geo true`` (its header comment says so), or ``lon``/``lat`` attributes are
given; plain network metres are refused (they need the net's projection). Times are
simulation seconds, placed after ``t0``. Read as capped events (:mod:`pipeline.ingest.xmlio`:
regular files, the decompressed cap, no DTD/entities, bounded depth) with elements cleared as
they are used, so memory stays flat; a line over the line cap (SUMO writes one element a line)
is one quarantine row and the rest of the file goes on.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pandas as pd

from pipeline.constructs.trace import RawChunk
from pipeline.errors import InputFileError
from pipeline.ingest.textio import CHUNK_ROWS, OVERLONG, Source, bad_line_reason, head_bytes, source_name
from pipeline.ingest.xmlio import xml_events

DEFAULT_T0 = "2020-01-01T00:00:00Z"


def read_fcd(source: Source, t0: str | None = None, chunk_rows: int = CHUNK_ROWS) -> Iterator[RawChunk]:
    """Read SUMO FCD XML (geo) as chunks of fixes named by vehicle id."""
    name = source_name(source)
    try:
        base_us = pd.Timestamp(t0 or DEFAULT_T0)
        base_us = (base_us.tz_localize("UTC") if base_us.tzinfo is None else base_us).value / 1000.0
    except ValueError:
        raise InputFileError(name, f"--t0 {t0!r} is not an ISO-8601 time") from None
    head = head_bytes(source, 16384).decode("utf-8", errors="replace")
    geo_header = 'fcd-output.geo value="true"' in head
    buf: dict[str, list] = {"row": [], "veh": [], "time": [], "lat": [], "lon": [], "speed": [], "raw": []}
    bad: list[tuple[int, str, str]] = []
    row = 0
    cur_time = None

    def flush():
        chunk = RawChunk(
            row_number=np.asarray(buf["row"], dtype=np.int64),
            time=np.asarray(buf["time"], dtype=object), lat=np.asarray(buf["lat"], dtype=object),
            lon=np.asarray(buf["lon"], dtype=object), speed_kmh=np.asarray(buf["speed"], dtype=object),
            speed_factor=3.6, vehicle_id=np.asarray(buf["veh"], dtype=object),
            raw=lambda i, raws=list(buf["raw"]): raws[i], bad=list(bad),
        )
        bad.clear()
        for v in buf.values():
            v.clear()
        return chunk

    # capped (a line over the cap is one "overlong" event), no DTD/entities, bounded depth
    with xml_events(source, "SUMO FCD XML") as events:
        for event, el in events:
            if event == "overlong":  # SUMO writes one vehicle a line: that row is quarantined, the rest goes on
                row += 1
                bad.append((row, bad_line_reason(OVERLONG.decode(), ""), ""))
                continue
            if event == "start":
                if el.tag == "timestep":
                    cur_time = el.get("time")
                continue
            if el.tag == "vehicle":
                row += 1
                a = el.attrib
                if "lon" in a or "lat" in a:
                    lon, lat = a.get("lon"), a.get("lat")
                elif geo_header:
                    lon, lat = a.get("x"), a.get("y")
                else:
                    raise InputFileError(name, "FCD coordinates are network metres, not geographic "
                                               "(run sumo with --fcd-output.geo true)")
                try:
                    tt = base_us + float(cur_time) * 1e6 if cur_time is not None else None
                except ValueError:
                    tt = f"bad timestep time {cur_time!r}"
                buf["row"].append(row)
                buf["veh"].append(a.get("id") or None)
                buf["time"].append(tt)
                buf["lat"].append(lat)
                buf["lon"].append(lon)
                buf["speed"].append(a.get("speed"))
                buf["raw"].append(f"time={cur_time} " + " ".join(f'{k}="{v}"' for k, v in a.items())[:900])
                el.clear()
                if len(buf["row"]) >= chunk_rows:
                    yield flush()
            elif el.tag == "timestep":
                el.clear()
    if buf["row"] or bad:
        yield flush()
