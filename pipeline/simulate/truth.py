"""Ground truth of a simulated history, as Parquet tables in ``<out>/truth/``.

* ``segments.parquet`` - per trip the true segment sequence: ``trip_id, seq, segment_id,
  t_enter, t_exit`` (UTC; the steps whose motion ends on the segment span
  ``(t_enter, t_exit]``, so consecutive segments tile the trip and integrating the CAN pack
  power over that interval gives ``elec_kwh``), ``mode`` (``ev`` / ``ice``), ``elec_kwh``
  (electricity drawn), ``ev_kwh`` (= ``elec_kwh`` when driven electrically, else null: the true
  EV energy of the traversal), exhaust ``co2_mg, nox_mg, pmx_mg``, ``fuel_mg``, ``dist_m``.
* ``trips.parquet`` - one row per trip (route, times, energy, files, counts).
* ``routes.parquet`` - the habitual routes (SUMO edges and segments, configured frequency).
* ``gps_artefacts.parquet`` - every injected GPS artefact: file, line, kind, whether ingest
  must quarantine it and the reason it should give.
* ``steps.parquet`` - every SUMO step of the car (position, speed, energy, segment).
"""

from __future__ import annotations

import numpy as np
import pandas as pd


def _utc(t: np.ndarray) -> pd.Series:
    return pd.to_datetime(np.round(np.asarray(t, dtype=float) * 1e6).astype("int64"), unit="us", utc=True)


def segment_runs(steps: pd.DataFrame, modes: dict, dt: float) -> pd.DataFrame:
    """Collapse a trip's steps into its true segment sequence (see module docstring)."""
    cols = ["trip_id", "seq", "segment_id", "t_enter", "t_exit", "mode", "elec_kwh", "ev_kwh",
            "co2_mg", "nox_mg", "pmx_mg", "fuel_mg", "dist_m", "n_steps", "ev_steps"]
    if steps.empty:
        return pd.DataFrame(columns=cols)
    seg = steps["segment_id"].fillna("\0").to_numpy()
    new = np.r_[True, seg[1:] != seg[:-1]]
    run = np.cumsum(new) - 1
    g = steps.assign(run=run, dist=steps["speed_ms"] * dt).groupby("run", sort=True)
    out = pd.DataFrame({
        "trip_id": g["trip_id"].first(),
        "seq": np.arange(run[-1] + 1),
        "segment_id": g["segment_id"].first(),
        "t_enter": _utc(g["t"].first().to_numpy() - dt),
        "t_exit": _utc(g["t"].last().to_numpy()),
        "elec_kwh": g["elec_wh"].sum().to_numpy() / 1000.0,
        "co2_mg": g["co2_mg"].sum().to_numpy(),
        "nox_mg": g["nox_mg"].sum().to_numpy(),
        "pmx_mg": g["pmx_mg"].sum().to_numpy(),
        "fuel_mg": g["fuel_mg"].sum().to_numpy(),
        "dist_m": g["dist"].sum().to_numpy(),
        "n_steps": g.size().to_numpy(),
        "ev_steps": g["ev"].sum().to_numpy(),
    })
    out["mode"] = ["ev" if modes.get(s, False) else "ice" for s in out["segment_id"]]
    out["ev_kwh"] = out["elec_kwh"].where(out["mode"] == "ev")
    return out[cols].reset_index(drop=True)


def route_segments(edges, index) -> list[str]:
    """Segments along a route of SUMO edges, in order, without repeats in a row."""
    out: list[str] = []
    for e in edges:
        for s, _, _ in index.on_edge(e):
            if not out or out[-1] != s:
                out.append(s)
    return out


def write_parquet(df: pd.DataFrame, path) -> None:
    """Parquet without pandas' index (deterministic bytes for equal content)."""
    df.to_parquet(path, index=False, compression="zstd")
