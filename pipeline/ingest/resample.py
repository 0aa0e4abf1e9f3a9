"""Irregular signal samples -> a 1 Hz grid on whole seconds (the GPS clock).

Continuous quantities (speed, current, voltage, SOC, fuel rate, RPM) are linearly
interpolated between samples; state-like ones (engine running, ignition) keep the last value
at or before the grid second, because interpolating a flag invents states. A grid second
gets a value only when a sample of that quantity lies within ``max_gap_s`` (no bridging over
a silent bus), and the grid only covers stretches where samples arrive.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from pipeline.db import insert_frame

#: How each can_signals quantity is put on the grid.
KIND = {
    "speed_kmh": "interp",
    "hv_current_a": "interp",
    "hv_voltage_v": "interp",
    "soc_pct": "interp",
    "fuel_rate_lph": "interp",
    "rpm": "interp",
    "engine_running": "last",
    "ignition_on": "last",
}

#: Below this speed (km/h) the car counts as standing still for EV mode.
MOVING_KMH = 1.0


def to_grid(samples: dict[str, tuple[np.ndarray, np.ndarray]], max_gap_s: float = 2.0) -> pd.DataFrame:
    """Resample per-quantity samples onto whole seconds.

    Parameters
    ----------
    samples : dict
        quantity -> (t_s, values): times in epoch seconds (float), any order, NaN values ignored.
    max_gap_s : float
        A grid second farther than this from every sample of a quantity is NULL for it.

    Returns
    -------
    pandas.DataFrame
        ``t_s`` (int64 epoch seconds) and one column per quantity; rows where every quantity is
        NULL are left out.
    """
    clean = {}
    for q, (t, v) in samples.items():
        t = np.asarray(t, dtype=float)
        v = np.asarray(v, dtype=float)
        ok = np.isfinite(t) & np.isfinite(v)
        order = np.argsort(t[ok], kind="stable")
        clean[q] = (t[ok][order], v[ok][order])
    all_t = np.sort(np.concatenate([t for t, _ in clean.values()])) if clean else np.zeros(0)
    if all_t.size == 0:
        return pd.DataFrame({"t_s": np.zeros(0, dtype=np.int64), **{q: np.zeros(0) for q in samples}})
    # Stretches of continuous data: split where no sample at all arrives for max_gap_s.
    cut = np.flatnonzero(np.diff(all_t) > max_gap_s)
    starts = np.concatenate([[all_t[0]], all_t[cut + 1]])
    ends = np.concatenate([all_t[cut], [all_t[-1]]])
    grid = np.concatenate([np.arange(np.ceil(a), np.floor(b) + 1) for a, b in zip(starts, ends)])
    grid = np.unique(grid)
    out = {"t_s": grid.astype(np.int64)}
    for q, (t, v) in clean.items():
        col = np.full(grid.size, np.nan)
        if t.size:
            i = np.searchsorted(t, grid, side="right")  # samples at or before: index i-1
            prev_t = np.where(i > 0, t[np.maximum(i - 1, 0)], -np.inf)
            next_t = np.where(i < t.size, t[np.minimum(i, t.size - 1)], np.inf)
            if KIND.get(q, "interp") == "last":
                ok = (i > 0) & (grid - prev_t <= max_gap_s)
                col[ok] = v[i[ok] - 1]
            else:
                near = np.minimum(grid - prev_t, next_t - grid)
                ok = near <= max_gap_s  # np.interp holds the end values, fine within the gap
                col[ok] = np.interp(grid[ok], t, v)
        out[q] = col
    df = pd.DataFrame(out)
    qs = [q for q in samples]
    return df[df[qs].notna().any(axis=1)].reset_index(drop=True) if qs else df


def derive(df: pd.DataFrame) -> pd.DataFrame:
    """Add derived quantities: engine_running from RPM when not given, HV power, EV mode.

    ``hv_power_kw`` = V x I / 1000 (sign as the current's: positive = discharge in the usual
    maps); ``ev_mode`` = engine not running while moving (speed > 1 km/h).
    """
    for q in ("speed_kmh", "engine_running", "hv_current_a", "hv_voltage_v", "soc_pct",
              "fuel_rate_lph", "rpm", "ignition_on"):
        if q not in df:
            df[q] = np.nan
    eng = df["engine_running"].to_numpy(dtype=float, na_value=np.nan, copy=True)
    rpm = df["rpm"].to_numpy(dtype=float, na_value=np.nan)
    fill = np.isnan(eng) & np.isfinite(rpm)
    eng[fill] = (rpm[fill] > 0).astype(float)
    df["engine_running"] = pd.array(np.where(np.isnan(eng), None, eng > 0.5), dtype="boolean")
    df["ignition_on"] = pd.array(
        np.where(df["ignition_on"].isna(), None, df["ignition_on"].to_numpy(dtype=float, na_value=np.nan) > 0.5), dtype="boolean")
    df["hv_power_kw"] = df["hv_voltage_v"] * df["hv_current_a"] / 1000.0
    spd = df["speed_kmh"].to_numpy(dtype=float, na_value=np.nan)
    known = np.isfinite(spd) & ~np.isnan(eng)
    ev = np.where(known, (eng <= 0.5) & (spd > MOVING_KMH), False)
    df["ev_mode"] = pd.array(np.where(known, ev, None), dtype="boolean")
    return df


def grid_window(df: pd.DataFrame, vehicle_id: str) -> dict:
    """``{vehicle: (first, last)}`` in epoch microseconds of grid rows (empty when there are none)."""
    if df.empty:
        return {}
    return {vehicle_id: (int(df["t_s"].min()) * 1_000_000, int(df["t_s"].max()) * 1_000_000)}


#: can_signals columns a grid row fills (trip_id comes from the trip re-split).
GRID_COLUMNS = ("vehicle_id", "t", "speed_kmh", "engine_running", "hv_current_a", "hv_voltage_v", "soc_pct",
                "fuel_rate_lph", "hv_power_kw", "ev_mode", "file_sha256", "rpm", "ignition_on", "source")


def insert_grids(con, frames: list[tuple[pd.DataFrame, str]], vehicle_id: str, source: str) -> list[tuple[int, int]]:
    """Insert the grid rows of several files of one vehicle into ``can_signals`` in one INSERT.

    A second the vehicle already has (in the table, or in an earlier file of ``frames``) is
    skipped, exactly as inserting file by file would. The check is one range query on this
    vehicle's seconds, not an anti-join per file: that join scans the table, so file by file
    it grew with the fleet's whole CAN history.

    Parameters
    ----------
    frames : list of (DataFrame, str)
        Each file's grid rows (``t_s`` and quantities) and its sha256.

    Returns
    -------
    list of (inserted, overlapping)
        Per file, in order.
    """
    parts = [df.assign(_file=k, file_sha256=sha) for k, (df, sha) in enumerate(frames) if not df.empty]
    if not parts:
        return [(0, 0)] * len(frames)
    df = pd.concat(parts, ignore_index=True)
    sizes = df.groupby("_file").size()
    df = df.drop_duplicates("t_s", keep="first")  # an earlier file's second wins, as file by file
    t_us = df["t_s"].to_numpy(np.int64) * 1_000_000
    have = con.execute("SELECT epoch_us(t) FROM can_signals WHERE vehicle_id = ? AND epoch_us(t) BETWEEN ? AND ?",
                       [vehicle_id, int(t_us.min()), int(t_us.max())]).fetchnumpy()
    df = df[~np.isin(t_us, next(iter(have.values())))]
    kept = df.groupby("_file").size()
    df = derive(df.drop(columns="_file").reset_index(drop=True))
    df["t"] = pd.to_datetime(df["t_s"], unit="s", utc=True).dt.as_unit("us")
    df["vehicle_id"] = vehicle_id
    df["source"] = source
    insert_frame(con, "can_signals", df[list(GRID_COLUMNS)], GRID_COLUMNS)
    return [(int(kept.get(k, 0)), int(sizes.get(k, 0) - kept.get(k, 0))) for k in range(len(frames))]


def insert_grid(con, df: pd.DataFrame, vehicle_id: str, file_sha256: str, source: str) -> tuple[int, int]:
    """Insert one file's grid rows into ``can_signals`` (see :func:`insert_grids`).

    Returns
    -------
    (inserted, overlapping) : tuple of int
    """
    return insert_grids(con, [(df, file_sha256)], vehicle_id, source)[0]
