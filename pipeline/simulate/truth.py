"""Ground truth of a simulated history, as Parquet tables in ``<out>/truth/``.

* ``segments.parquet`` - per trip the true segment sequence: ``trip_id, seq, segment_id,
  t_enter, t_exit`` (UTC; the steps whose motion ends on the segment span
  ``(t_enter, t_exit]``, so consecutive segments tile the trip and integrating the CAN pack
  power over that interval gives ``elec_kwh``), ``mode`` (``ev`` / ``ice``), ``elec_kwh``
  (electricity drawn), ``ev_kwh`` (= ``elec_kwh`` when driven electrically, else null: the true
  EV energy of the traversal), exhaust ``co2_mg, nox_mg``, ``fuel_mg``, ``pmx_mg`` (HBEFA4's
  PMx includes brake and tyre wear, so it is not zero in EV mode; CO2, NOx and fuel are),
  ``dist_m``.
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


def segment_runs(steps: pd.DataFrame, modes: dict, dt: float, successors: dict | None = None,
                 lengths: dict | None = None) -> pd.DataFrame:
    """Collapse a trip's steps into its true segment sequence (see module docstring).

    A segment shorter than one step's travel may hold no step end. With the network's
    ``successors`` (segment -> set of next segments) such a skipped segment is put back: where
    two consecutive segments are not successors, the shortest chain of at most
    :data:`MAX_SKIPPED` segments joining them (no longer than the step could travel) is
    inserted with ``n_steps = 0``, ``t_enter = t_exit`` = the time the next segment was entered,
    and null amounts (their energy is booked in the next segment's step).
    """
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
        "first_step_m": g["dist"].first().to_numpy(),
    })
    if successors:
        out = _insert_skipped(out, successors, lengths or {})
    out["mode"] = ["ev" if modes.get(s, False) else "ice" for s in out["segment_id"]]
    out["ev_kwh"] = out["elec_kwh"].where(out["mode"] == "ev")
    out["seq"] = np.arange(len(out))
    return out[cols].reset_index(drop=True)


#: Longest chain of step-less segments put back between two observed ones.
MAX_SKIPPED = 3


def _chain(successors: dict, lengths: dict, a: str, b: str, max_m: float) -> list[str] | None:
    """Shortest (by length) chain a -> x1..xk -> b with k <= MAX_SKIPPED, total x length <= max_m."""
    frontier = [(0.0, [a])]
    best = None
    for _ in range(MAX_SKIPPED):
        nxt = []
        for used, path in frontier:
            for s in successors.get(path[-1], ()):
                if s in path:
                    continue
                if b in successors.get(s, ()):
                    tot = used + lengths.get(s, 0.0)
                    if tot <= max_m and (best is None or tot < best[0]):
                        best = (tot, path[1:] + [s])
                nxt.append((used + lengths.get(s, 0.0), path + [s]))
        frontier = [f for f in nxt if f[0] <= max_m]
        if best is not None or not frontier:
            break
    return best[1] if best else None


def _insert_skipped(runs: pd.DataFrame, successors: dict, lengths: dict) -> pd.DataFrame:
    rows = runs.to_dict("records")
    out: list[dict] = []
    for prev, r in zip([None] + rows[:-1], rows):
        a, b = (prev or {}).get("segment_id"), r["segment_id"]
        if isinstance(a, str) and isinstance(b, str) and b not in successors.get(a, ()):
            # a joined junction can hide a short connector inside SUMO's internal lanes: allow 40 m
            chain = _chain(successors, lengths, a, b, max(40.0, r["first_step_m"] + 10.0))
            for s in chain or []:
                out.append({**{k: np.nan for k in r}, "trip_id": r["trip_id"], "segment_id": s,
                            "t_enter": r["t_enter"], "t_exit": r["t_enter"], "n_steps": 0, "ev_steps": 0})
        out.append(r)
    df = pd.DataFrame(out, columns=runs.columns)
    df["n_steps"] = df["n_steps"].astype("int64")
    df["ev_steps"] = df["ev_steps"].astype("int64")
    return df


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


def compare_quarantine(out_dir, quarantined) -> dict:
    """Check ingest's quarantine against the injected GPS artefacts of a simulated history.

    Parameters
    ----------
    out_dir : path
        The simulator's output folder (reads ``truth/gps_artefacts.parquet``).
    quarantined : iterable of (source_path, row_number, reason)
        Rows of the ``quarantine`` table for the GPS files.

    Returns
    -------
    dict
        ``expected`` and ``quarantined`` counts, ``exact`` (same file/row set), ``reasons_ok``
        (each reason starts with the expected prefix), ``unexpected`` and ``missed`` rows.
    """
    from pathlib import Path

    art = pd.read_parquet(Path(out_dir) / "truth" / "gps_artefacts.parquet")
    want = art[art["expect_quarantine"]]
    exp = {(Path(f).name, int(r)): p for f, r, p in want[["gps_file", "row_number", "reason_prefix"]].itertuples(index=False)}
    got = {(Path(p).name, int(r)): reason for p, r, reason in quarantined}
    return {"expected": len(exp), "quarantined": len(got), "exact": got.keys() == exp.keys(),
            "reasons_ok": all(str(got.get(k, "")).startswith(p) for k, p in exp.items()),
            "unexpected": sorted(set(got) - set(exp)), "missed": sorted(set(exp) - set(got))}

