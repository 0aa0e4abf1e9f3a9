"""Timestamps in input files -> integer microseconds since the Unix epoch, UTC.

Accepted: ISO-8601 text (with or without offset; without one it is read as UTC), and
numbers of seconds, milliseconds, microseconds or nanoseconds since the epoch. The unit of a
number is told by its size (a car log from 1990..2100 in seconds is ~1e9, in ms ~1e12), per
value, so a column that mixes units still reads right; anything outside 1990..2100 is refused
rather than guessed.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

#: Plausible time range for vehicle data (microseconds since the epoch).
T_MIN_US = int(pd.Timestamp("1990-01-01", tz="UTC").value // 1000)
T_MAX_US = int(pd.Timestamp("2100-01-01", tz="UTC").value // 1000)


def numeric_to_us(x: np.ndarray) -> np.ndarray:
    """Epoch numbers (s / ms / us / ns, told by magnitude) -> float microseconds (NaN kept)."""
    a = np.abs(x)
    scale = np.where(a < 1e11, 1e6, np.where(a < 1e14, 1e3, np.where(a < 1e17, 1.0, 1e-3)))
    return x * scale


def parse_times(values) -> tuple[np.ndarray, np.ndarray]:
    """Parse a column of timestamps.

    Parameters
    ----------
    values : sequence
        Strings and/or numbers as read from the file (None / "" for a missing time).

    Returns
    -------
    t_us : numpy.ndarray of int64
        Microseconds since the epoch, UTC; 0 where the value is bad.
    reasons : numpy.ndarray of object
        None where the value is good, else why not (for the quarantine).
    """
    s = pd.Series(values, dtype=object) if not isinstance(values, pd.Series) else values.astype(object)
    n = len(s)
    reasons = np.full(n, None, dtype=object)
    t = np.full(n, np.nan)
    if n == 0:
        return np.zeros(0, dtype=np.int64), reasons
    if pd.api.types.infer_dtype(s, skipna=False) == "string":
        txt = s.str.strip()
    else:
        txt = s.map(lambda v: "" if v is None or (isinstance(v, float) and np.isnan(v)) else str(v).strip())
    empty = (txt == "").to_numpy()
    try:  # all numbers (epoch times): numpy parses the text directly
        num = np.asarray(txt.to_numpy(dtype=object), dtype=float)
    except (ValueError, TypeError):
        num = pd.to_numeric(txt.where(~empty, None), errors="coerce").to_numpy(dtype=float)
    is_num = np.isfinite(num)
    t[is_num] = numeric_to_us(num[is_num])
    rest = ~is_num & ~empty
    if rest.any():
        parsed = pd.to_datetime(txt[rest], utc=True, errors="coerce", format="ISO8601")
        ok = parsed.notna().to_numpy()
        vals = np.full(len(parsed), np.nan)
        vals[ok] = parsed[ok].dt.as_unit("us").astype("int64").to_numpy().astype(float)
        t[rest] = vals
    reasons[empty] = "missing time"
    bad_txt = rest & ~np.isfinite(t)
    for i in np.flatnonzero(bad_txt):
        reasons[i] = f"unparseable time {txt.iat[i][:40]!r}"
    good = np.isfinite(t)
    out_of_range = good & ((t < T_MIN_US) | (t > T_MAX_US))
    for i in np.flatnonzero(out_of_range):
        reasons[i] = f"time {txt.iat[i][:40]!r} outside 1990..2100"
    good &= ~out_of_range
    t_us = np.zeros(n, dtype=np.int64)
    t_us[good] = np.round(t[good]).astype(np.int64)
    return t_us, reasons
