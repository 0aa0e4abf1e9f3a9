"""The Dublin City Council footfall layout: hourly counts per counter, and counter locations.

``footfall_2023_hourly.csv``: ``Time`` (DD/MM/YYYY HH:MM) then, per counter, a total column
and mostly ``... IN`` / ``... OUT`` direction splits. Only the totals are used (a counter
with only IN/OUT columns gets their sum). An empty cell is *no reading*: it stays missing
and is never read as zero. A cell that is not a number, or is negative, is quarantined and
treated as missing; the rest of the file goes on.

``footfall_counter_locations.csv``: ``Counter Locations,Latitude,Longitude``. Its names
match the footfall columns up to small spelling differences ("st" vs "Street", case,
punctuation, a trailing "Pedestrian"), so names are normalised first and then matched
with :mod:`difflib`; what still does not match is reported.
"""

from __future__ import annotations

import difflib
import re
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.errors import InputFileError
from pipeline.ingest.textio import check_header_width, csv_with_header

_DIRECTION = re.compile(r"\s+(?:pedestrians?\s+)?(in|out)\s*$", re.IGNORECASE)
_ABBREV = {"street": "st", "road": "rd", "place": "pl", "terrace": "tce", "upper": "upp", "lower": "low",
           "bridge": "br", "saint": "st", "avenue": "ave", "quay": "qy"}
_NOISE = {"pedestrian", "pedestrians", "the"}

#: difflib similarity needed to accept a fuzzy name match.
MATCH_CUTOFF = 0.85


def normalise_name(name: str) -> str:
    """Lower case, no punctuation, common street words abbreviated, noise words dropped."""
    s = re.sub(r"[’'`.]", "", str(name).lower())
    words = re.split(r"[^a-z0-9]+", s)
    return " ".join(_ABBREV.get(w, w) for w in words if w and w not in _NOISE)


def match_counters(columns: list[str], locations: list[str]) -> tuple[dict[str, str], list[str], list[str]]:
    """Pair footfall counter columns with location names, one to one.

    Returns
    -------
    (dict, list, list)
        column -> location name; columns with no location; locations with no column.
    """
    norm_loc = {}
    for loc in locations:
        norm_loc.setdefault(normalise_name(loc), loc)
    pairs: dict[str, str] = {}
    taken: set[str] = set()
    for col in columns:  # exact (after normalising) first, so fuzzy matching cannot steal them
        n = normalise_name(col)
        if n in norm_loc and norm_loc[n] not in taken:
            pairs[col] = norm_loc[n]
            taken.add(norm_loc[n])
    for col in columns:
        if col in pairs:
            continue
        free = [n for n, loc in norm_loc.items() if loc not in taken]
        best = difflib.get_close_matches(normalise_name(col), free, n=1, cutoff=MATCH_CUTOFF)
        if best:
            pairs[col] = norm_loc[best[0]]
            taken.add(norm_loc[best[0]])
    return pairs, [c for c in columns if c not in pairs], [l for l in locations if l not in taken]


def _records(path) -> tuple[list[str], list[tuple[int, list[str]]], list[tuple[int, str, str]]]:
    """Header, ``(line, fields)`` records and quarantine rows of a CSV, through the capped core.

    Regular files only, the per-file decompressed cap, the header column cap (a file error),
    and a line over the line cap or a malformed record as one quarantine row
    (:mod:`pipeline.ingest.textio`).
    """
    header, rows = csv_with_header(path)
    check_header_width(str(path), len(header))
    recs, bad = [], []
    for i, rec, err in rows:
        if rec is None:
            bad.append((i, err, ""))
        else:
            recs.append((i, rec))
    return list(header), recs, bad


def read_locations(path: str | Path) -> tuple[pd.DataFrame, list[tuple[int, str, str]]]:
    """Counter locations and the rows that could not be used (row_number, reason, raw)."""
    header, recs, bad = _records(path)
    if len(header) < 3:
        raise InputFileError(path, "expected a header 'Counter Locations,Latitude,Longitude'")
    rows = []
    for i, rec in recs:
        raw = ",".join(rec)[:1000]
        try:
            name, lat, lon = rec[0].strip(), float(rec[1]), float(rec[2])
        except (ValueError, IndexError):
            bad.append((i, "latitude/longitude is not a number", raw))
            continue
        if not (-90 <= lat <= 90 and -180 <= lon <= 180) or not name:
            bad.append((i, f"latitude {lat} / longitude {lon} out of range or no name", raw))
            continue
        rows.append((name, lat, lon))
    return pd.DataFrame(rows, columns=["name", "lat", "lon"]), bad


def read_footfall(path: str | Path) -> tuple[pd.DataFrame, list[tuple[int, str, str]]]:
    """Hourly totals per counter (NaN = no reading) and the quarantined cells/rows.

    Returns
    -------
    (pandas.DataFrame, list)
        Index ``time`` (naive local time), one float column per counter; quarantine rows
        (row_number = line in the file, reason, raw cell).
    """
    header, recs, bad = _records(path)
    seen: dict[str, int] = {}
    for k, h in enumerate(header):  # a repeated name becomes "name.1", as pandas.read_csv names it
        n = seen.get(h, 0)
        seen[h] = n + 1
        header[k] = f"{h}.{n}" if n else h
    width = len(header)
    kept, line = [], []
    for i, rec in recs:
        if len(rec) > width:  # a row that does not fit the header is that row's problem, not the file's
            bad.append((i, f"{len(rec)} fields, the header has {width}", ",".join(rec)[:1000]))
            continue
        kept.append(rec + [""] * (width - len(rec)))  # a short row: the cells it lacks are no reading
        line.append(i)
    raw = pd.DataFrame(kept, columns=header, dtype=str)
    line = np.asarray(line, dtype=np.int64)
    if "Time" not in raw.columns:
        raise InputFileError(path, "no 'Time' column (expected the footfall layout: Time, then one column per counter)")
    t = pd.to_datetime(raw["Time"].str.strip(), format="%d/%m/%Y %H:%M", errors="coerce")
    for i in np.flatnonzero(t.isna().to_numpy()):
        bad.append((int(line[i]), f"Time {raw['Time'].iloc[i]!r} is not DD/MM/YYYY HH:MM", raw["Time"].iloc[i]))
    cols = [c for c in raw.columns if c != "Time"]
    totals = [c for c in cols if not _DIRECTION.search(c)]
    have = {normalise_name(c) for c in totals}
    split: dict[str, list[str]] = {}
    for c in cols:
        if _DIRECTION.search(c):
            split.setdefault(_DIRECTION.sub("", c).strip(), []).append(c)
    out = {}
    # A direction pair whose base name extends a total's name ("... East Channel 1 IN") is a
    # split of that total, not a counter of its own.
    orphan = [b for b in split if not any(normalise_name(b).startswith(h) for h in have)]
    for c in totals + orphan:
        src = [c] if c in totals else split[c]
        vals = []
        for s in src:
            cell = raw[s].str.strip()
            v = pd.to_numeric(cell, errors="coerce")
            nonnum = (cell != "") & v.isna()
            neg = v < 0
            for i in np.flatnonzero(nonnum.to_numpy()):
                bad.append((int(line[i]), f"counter {s!r}: count {cell.iloc[i]!r} is not a number", cell.iloc[i]))
            for i in np.flatnonzero(neg.to_numpy()):
                bad.append((int(line[i]), f"counter {s!r}: negative count {cell.iloc[i]}", cell.iloc[i]))
            vals.append(v.where(~neg))
        out[c] = vals[0] if len(vals) == 1 else sum(vals[1:], vals[0])  # NaN if a direction is missing
    wide = pd.DataFrame(out).set_axis(t, axis=0)
    wide = wide[wide.index.notna()]
    wide.index.name = "time"
    return wide.astype(float), bad


def hourly_profiles(wide: pd.DataFrame) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Mean persons per counter by hour of day (0-23) and by hour of week (0-167).

    Hour of week: Monday 00:00-00:59 = 0 ... Sunday 23:00 = 167. Missing readings are left
    out of the means (a counter with no reading at some hour has no value there).

    Returns
    -------
    (pandas.DataFrame, pandas.DataFrame)
        Long frames counter, hour, persons, n (readings averaged) and counter, how, persons, n.
    """
    long = wide.reset_index().melt(id_vars="time", var_name="counter", value_name="persons").dropna(subset=["persons"])
    long["hour"] = long["time"].dt.hour
    long["how"] = long["time"].dt.dayofweek * 24 + long["hour"]
    day = long.groupby(["counter", "hour"], as_index=False).agg(persons=("persons", "mean"), n=("persons", "size"))
    week = long.groupby(["counter", "how"], as_index=False).agg(persons=("persons", "mean"), n=("persons", "size"))
    return day, week
