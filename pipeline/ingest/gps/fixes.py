"""Validation rules for GPS fixes; each rejected fix gets a quarantine reason.

Per value: coordinates missing, not numbers, NaN, out of range, or exactly (0, 0) (a
receiver without a fix); speed not a number or negative. Per stream (one vehicle, or one
vehicle-trip of a file that numbers its trips): a fix at the same time as the last kept fix
(duplicate), earlier than it (time going backwards), or too far from it for a car
(> ``max_speed_mps``). A fix is always compared with the last *kept* fix, so of a lone
outlier between two good fixes only the outlier goes, never its good neighbours; and when
``reanchor_after`` consecutive rejected fixes agree with each other, the stream is taken to
have moved (the earlier anchor was the outlier) and goes on from the newest one.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from pipeline.geometry import haversine_m

#: A car does not move faster than this between two fixes (252 km/h).
MAX_SPEED_MPS = 70.0
#: Consecutive mutually consistent "jump" fixes after which the stream re-anchors.
REANCHOR_AFTER = 3

_OK, _DUP, _BACK, _JUMP = 0, 1, 2, 3


#: Faster than this (km/h) a speed value is not a car's.
MAX_SPEED_KMH = 500.0


def _blank(raw) -> np.ndarray:
    """True where a raw value is missing (None, NaN, empty or blank text)."""
    s = pd.Series(raw, dtype=object)
    if pd.api.types.infer_dtype(s, skipna=False) == "string":
        return (s.str.strip() == "").to_numpy(dtype=bool)
    return s.map(lambda v: v is None or (isinstance(v, float) and np.isnan(v)) or str(v).strip() == "").to_numpy(dtype=bool)


def check_values(lat_raw, lon_raw, speed_raw=None, speed_factor: float = 1.0
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Numeric and range checks of coordinates (and speed) for one chunk.

    ``speed_factor`` turns the file's speed unit into km/h (3.6 for m/s).

    Returns
    -------
    lat, lon, speed_kmh : numpy.ndarray of float
    reasons : numpy.ndarray of object
        None for a good row, else the first failed rule.
    """
    n = len(lat_raw)
    reasons = np.full(n, None, dtype=object)
    lat = _to_float(lat_raw)
    lon = _to_float(lon_raw)
    lat_txt = pd.Series(lat_raw, dtype=object)
    lon_txt = pd.Series(lon_raw, dtype=object)
    for name, arr, txt, lim in (("latitude", lat, lat_txt, 90.0), ("longitude", lon, lon_txt, 180.0)):
        bad = ~np.isfinite(arr) | (np.abs(arr) > lim)
        for i in np.flatnonzero(bad & (reasons == None)):  # noqa: E711 - elementwise on object array
            v = txt.iat[i]
            if v is None or str(v).strip() == "":
                reasons[i] = f"missing {name}"
            elif np.isnan(arr[i]):
                reasons[i] = f"{name} {str(v)[:30]!r} is not a number"
            else:
                reasons[i] = f"{name} {arr[i]:g} out of range (|{name}| <= {lim:g})"
    zero = (lat == 0.0) & (lon == 0.0)
    reasons[zero & (reasons == None)] = "latitude and longitude both 0 (receiver had no fix)"  # noqa: E711
    if speed_raw is None:
        speed = np.full(n, np.nan)
    else:
        with np.errstate(over="ignore", invalid="ignore"):
            speed = _to_float(speed_raw) * speed_factor
        stxt = pd.Series(speed_raw, dtype=object)
        given = ~_blank(speed_raw)
        bad = given & (~np.isfinite(speed) | (speed < 0) | (speed > MAX_SPEED_KMH))
        for i in np.flatnonzero(bad & (reasons == None)):  # noqa: E711
            reasons[i] = f"speed {str(stxt.iat[i])[:30]!r} is not a number in 0..{MAX_SPEED_KMH:g} km/h"
        speed[~given] = np.nan
    return lat, lon, speed, reasons


def _to_float(raw) -> np.ndarray:
    """Values -> float64 (NaN where not a number); the fast numpy parse first, pandas when it refuses."""
    if isinstance(raw, np.ndarray) and raw.dtype.kind == "f":
        return raw.astype(float)
    try:
        return np.asarray(raw, dtype=float).copy()
    except (ValueError, TypeError):
        return pd.to_numeric(pd.Series(raw, dtype=object), errors="coerce").to_numpy(dtype=float, copy=True)


class _Stream:
    """Carry-over state of one stream: the last kept fix and the run of rejected jumps."""

    __slots__ = ("has", "t", "lat", "lon", "row", "cand_n", "cand_t", "cand_lat", "cand_lon")

    def __init__(self):
        self.has = False
        self.cand_n = 0


def _walk(t, lat, lon, rown, st: _Stream, max_speed: float, reanchor_after: int):
    """Apply the sequence rules to one stream's fixes (file order); ``st`` carries over chunks.

    Every fix is compared with the last kept one. That is the same as comparing with the
    previous fix wherever nothing was rejected, so the comparison with the predecessor is
    done for all fixes at once (numpy) and the fix-by-fix walk only runs from a suspect fix
    until the stream is back in step: clean data costs no Python loop per row.
    Returns (code, ref_row, value) arrays.
    """
    n = t.shape[0]
    code = np.zeros(n, np.int8)
    ref = np.zeros(n, np.int64)
    val = np.zeros(n)
    if n == 0:
        return code, ref, val
    start = 0
    if not st.has:
        st.has, st.t, st.lat, st.lon, st.row, st.cand_n = True, t[0], lat[0], lon[0], rown[0], 0
        start = 1
    pt = np.r_[st.t, t[:-1]]
    pla = np.r_[st.lat, lat[:-1]]
    plo = np.r_[st.lon, lon[:-1]]
    dt = (t - pt) / 1e6
    with np.errstate(divide="ignore", invalid="ignore"):
        ok_prev = (dt > 0) & (haversine_m(pla, plo, lat, lon) <= max_speed * dt)
    suspects = np.flatnonzero(~ok_prev)
    synced = st.cand_n == 0  # the last kept fix is the predecessor of fix `start`
    i = start
    while i < n:
        if synced:
            k = np.searchsorted(suspects, i)
            j = int(suspects[k]) if k < suspects.size else n
            if j > i:  # fixes i..j-1 each pass against their predecessor = the last kept fix
                st.t, st.lat, st.lon, st.row = t[j - 1], lat[j - 1], lon[j - 1], rown[j - 1]
            i = j
            if i >= n:
                break
        # Slow path: fix i against the last kept fix.
        d_t = (t[i] - st.t) / 1e6
        if d_t == 0:
            code[i], ref[i] = _DUP, st.row
            synced = False
        elif d_t < 0:
            code[i], ref[i], val[i] = _BACK, st.row, -d_t
            synced = False
        else:
            v = float(haversine_m(st.lat, st.lon, lat[i], lon[i])) / d_t
            if v > max_speed:
                # A run of rejected fixes that agree with each other means the anchor was wrong.
                consistent = False
                if st.cand_n > 0:
                    dtc = (t[i] - st.cand_t) / 1e6
                    consistent = dtc > 0 and float(haversine_m(st.cand_lat, st.cand_lon, lat[i], lon[i])) / dtc <= max_speed
                st.cand_n = st.cand_n + 1 if consistent else 1
                st.cand_t, st.cand_lat, st.cand_lon = t[i], lat[i], lon[i]
                if st.cand_n >= reanchor_after:
                    st.t, st.lat, st.lon, st.row, st.cand_n = t[i], lat[i], lon[i], rown[i], 0
                    synced = True
                else:
                    code[i], ref[i], val[i] = _JUMP, st.row, v
                    synced = False
            else:
                st.t, st.lat, st.lon, st.row, st.cand_n = t[i], lat[i], lon[i], rown[i], 0
                synced = True
        i += 1
    return code, ref, val


class FixValidator:
    """Sequence rules over a file read in chunks; keeps the last kept fix per stream.

    Parameters
    ----------
    max_speed_mps : float
        Fastest plausible movement between two fixes.
    reanchor_after : int
        Consecutive consistent rejected fixes after which the stream moves on.
    """

    def __init__(self, max_speed_mps: float = MAX_SPEED_MPS, reanchor_after: int = REANCHOR_AFTER):
        self.max_speed = float(max_speed_mps)
        self.reanchor_after = float(reanchor_after)
        self.state: dict = {}

    def check(self, keys: np.ndarray, t_us: np.ndarray, lat: np.ndarray, lon: np.ndarray,
              row_numbers: np.ndarray, reasons: np.ndarray) -> None:
        """Fill ``reasons`` (in place) for fixes that break a sequence rule.

        Only rows whose reason is still None take part (a row already rejected for its
        values never becomes anyone's anchor). ``keys`` names each row's stream.
        """
        live = np.flatnonzero(reasons == None)  # noqa: E711
        if live.size == 0:
            return
        k = pd.Series(keys[live], dtype=object).fillna("")
        for key, idx in k.groupby(k, sort=False).indices.items():
            rows = live[idx]
            st = self.state.get(key)
            if st is None:
                st = self.state[key] = _Stream()
            code, ref, val = _walk(t_us[rows].astype(np.float64), lat[rows], lon[rows],
                                   np.asarray(row_numbers[rows], dtype=np.int64), st, self.max_speed,
                                   int(self.reanchor_after))
            for j in np.flatnonzero(code):
                r = rows[j]
                c = code[j]
                if c == _DUP:
                    reasons[r] = f"duplicate fix (same time as row {ref[j]})"
                elif c == _BACK:
                    reasons[r] = f"time goes backwards ({val[j]:.3f} s before row {ref[j]})"
                else:
                    reasons[r] = (f"impossible jump from row {ref[j]}: {val[j]:.0f} m/s "
                                  f"> {self.max_speed:g} m/s")
