"""Per-segment and per-run metrics of a replayed trip.

Per segment (in driving order): time in, time out, metres and seconds driven electric, SUMO's
electricity (kWh) and exhaust (CO2, NOx, PMx in mg), the planned fraction x, the density
d_s of the trip's hour, the persons SUMO counted on the segment's edges while the car was
there, and the pedestrian exposure = exhaust × people present (two ways: × d_s, the planner's
model of the pavement; × SUMO's walkers on the car's edge at that step, counted in the run itself).

Per run: energy used against the budget (an overrun is more than ``OVERRUN_TOL_KWH`` above),
the paper's clean-air factor Σ d_s x_s (planned x, and realised: EV share of the metres
driven), the realised objective Σ d_s × EV kWh on s, exhaust totals and exposures.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pandas as pd

from pipeline.validate.replay import Run
from pipeline.validate.pieces import base_segment

#: Energy above the budget by more than this (kWh, 0.1 Wh) counts as an overrun.
OVERRUN_TOL_KWH = 1e-4

SEGMENT_COLUMNS = ["trip_id", "strategy", "seq", "segment_id", "t_enter", "t_exit", "length_m", "ev_m", "ev_s",
                   "x", "elec_kwh", "co2_mg", "nox_mg", "pmx_mg", "density", "persons_sumo",
                   "exposure_nox_density", "exposure_nox_sumo", "energy_used_kwh"]


def segment_table(run: Run, density_of: Callable[[str, int], float], persons: pd.DataFrame,
                  dt: float = 1.0) -> pd.DataFrame:
    """Aggregate a run's steps per segment (pieces folded into their segment).

    The persons the car met are the steps' own ``persons_present`` (counted per step in the
    run, :func:`pipeline.validate.replay.replay_runs`); steps without it take ``persons``
    (``sumo_edge_id, minute, persons_present``) by edge and minute."""
    st = run.steps
    if st is None or st.empty:
        return pd.DataFrame(columns=SEGMENT_COLUMNS)
    st = st.copy()
    st["seg"] = [base_segment(s) for s in st["segment_id"]]
    st = st[st["seg"].notna()]
    if "persons_present" not in st:  # counts per edge and minute (SUMO edgeData) instead of per step
        st["minute"] = (st["t"] // 60.0).astype("int64")
        if len(persons):
            st = st.merge(persons.rename(columns={"sumo_edge_id": "edge"}), on=["edge", "minute"], how="left")
        else:
            st["persons_present"] = 0.0
    st["persons_present"] = st["persons_present"].fillna(0.0)
    st["dist_m"] = st["speed_ms"] * dt
    st["ev_dist"] = np.where(st["ev"], st["dist_m"], 0.0)
    st["ev_dt"] = np.where(st["ev"], dt, 0.0)
    st["nox_x_persons"] = st["nox_mg"] * st["persons_present"]
    # A segment driven twice is two rows (traversal number = change of segment).
    st["trav"] = (st["seg"] != st["seg"].shift()).cumsum()
    g = st.groupby("trav", sort=True)
    seg = pd.DataFrame({
        "segment_id": g["seg"].first(), "t_enter": g["t"].min() - dt, "t_exit": g["t"].max(),
        "length_m": g["dist_m"].sum(), "ev_m": g["ev_dist"].sum(), "ev_s": g["ev_dt"].sum(),
        "elec_kwh": g["elec_wh"].sum() / 1000.0, "co2_mg": g["co2_mg"].sum(), "nox_mg": g["nox_mg"].sum(),
        "pmx_mg": g["pmx_mg"].sum(), "persons_sumo": g["persons_present"].mean(),
        "exposure_nox_sumo": g["nox_x_persons"].sum(),
    }).reset_index(drop=True)
    xs = {}
    for d in run.decisions:
        xs.setdefault(d["segment_id"], d["x"])
    seg["x"] = [xs.get(s, 0.0) for s in seg["segment_id"]]
    seg["density"] = [density_of(s, run.hour) for s in seg["segment_id"]]
    seg["exposure_nox_density"] = seg["nox_mg"] * seg["density"]
    seg["energy_used_kwh"] = seg["elec_kwh"].cumsum()
    seg.insert(0, "seq", np.arange(len(seg)))
    seg.insert(0, "strategy", run.strategy)
    seg.insert(0, "trip_id", run.trip_id)
    return seg[SEGMENT_COLUMNS]


def run_summary(run: Run, seg: pd.DataFrame, budget_kwh: float) -> dict:
    """One row of ``validation``: a trip under a strategy."""
    used = float(seg["elec_kwh"].sum()) if len(seg) else 0.0
    dist = float(seg["length_m"].sum()) if len(seg) else 0.0
    d = seg["density"] if len(seg) else pd.Series(dtype=float)
    ev_share = (seg["ev_m"] / seg["length_m"].where(seg["length_m"] > 0)).fillna(0.0) if len(seg) else d
    first = seg.drop_duplicates("segment_id") if len(seg) else seg
    return {
        "trip_id": run.trip_id, "strategy": run.strategy, "hour": int(run.hour),
        "budget_kwh": float(budget_kwh), "energy_used_kwh": used,
        "overrun": bool(used > budget_kwh + OVERRUN_TOL_KWH), "overrun_kwh": max(0.0, used - budget_kwh),
        "clean_air": float((first["density"] * first["x"]).sum()) if len(seg) else 0.0,
        "clean_air_realised": float((d * ev_share).sum()) if len(seg) else 0.0,
        "objective_realised": float((seg["density"] * seg["elec_kwh"].clip(lower=0)).sum()) if len(seg) else 0.0,
        "co2_g": float(seg["co2_mg"].sum()) / 1000.0 if len(seg) else 0.0,
        "nox_g": float(seg["nox_mg"].sum()) / 1000.0 if len(seg) else 0.0,
        "pmx_g": float(seg["pmx_mg"].sum()) / 1000.0 if len(seg) else 0.0,
        "exposure_nox_density": float(seg["exposure_nox_density"].sum()) if len(seg) else 0.0,
        "exposure_nox_sumo": float(seg["exposure_nox_sumo"].sum()) if len(seg) else 0.0,
        "ev_share_m": float(seg["ev_m"].sum() / dist) if dist > 0 else 0.0,
        "distance_m": dist, "duration_s": float(run.sim_s), "segments": int(len(seg)),
        "replans": len(run.decisions), "walkers": int(run.walkers),
        "arrived": bool(run.arrived), "teleported": bool(run.teleported),
        "wall_s": float(run.wall_s), "error": run.error, "guard_cut": bool(run.guard_cut),
        "guard_cut_t": run.guard_cut_t, "guard_cut_ev_m": _guard_cut_ev_m(run, seg),
    }


def _guard_cut_ev_m(run: Run, seg: pd.DataFrame) -> float:
    """How much the budget guard took away: planned electric metres (x·metres driven) not driven
    electric on the segments from the cut on (0 when it did not act)."""
    if run.guard_cut_t is None or not len(seg):
        return 0.0
    after = seg[seg["t_exit"] >= run.guard_cut_t]
    return float((after["x"] * after["length_m"] - after["ev_m"]).clip(lower=0).sum())


def reductions(summary: pd.DataFrame, against: str, column: str = "exposure_nox_density") -> pd.DataFrame:
    """Per strategy: median and quartiles of the per-trip relative reduction of ``column``
    against strategy ``against`` (1 - value / reference; trips where the reference is 0 are left
    out and counted)."""
    ref = summary[summary["strategy"] == against].set_index("trip_id")[column]
    rows = []
    for name, g in summary.groupby("strategy", sort=False):
        v = g.set_index("trip_id")[column].reindex(ref.index)
        ok = (ref > 0) & v.notna()
        red = 1.0 - v[ok] / ref[ok]
        rows.append({"strategy": name, "against": against, "trips": int(ok.sum()),
                     "trips_reference_zero": int((ref <= 0).sum()),
                     "median": float(red.median()) if len(red) else float("nan"),
                     "q25": float(red.quantile(0.25)) if len(red) else float("nan"),
                     "q75": float(red.quantile(0.75)) if len(red) else float("nan"),
                     "mean": float(red.mean()) if len(red) else float("nan")})
    return pd.DataFrame(rows)


def strategy_table(summary: pd.DataFrame) -> pd.DataFrame:
    """The report's table: per strategy, means and counts over the trips."""
    cut = summary["guard_cut"] if "guard_cut" in summary else pd.Series(False, index=summary.index)
    summary = summary.assign(guard_cut=cut.fillna(False).astype(bool), overrun=summary["overrun"].astype(bool))
    g = summary.groupby("strategy", sort=False)
    return pd.DataFrame({
        "trips": g.size(), "energy_used_kwh": g["energy_used_kwh"].mean(),
        "energy_used_p95_kwh": g["energy_used_kwh"].quantile(0.95),
        "overruns": g["overrun"].sum().astype(int), "max_overrun_kwh": g["overrun_kwh"].max(),
        "guard_cuts": g["guard_cut"].sum().astype(int),
        "guard_cut_ev_m": g["guard_cut_ev_m"].sum() if "guard_cut_ev_m" in summary else 0.0,
        "clean_air": g["clean_air"].mean(), "clean_air_realised": g["clean_air_realised"].mean(),
        "nox_g": g["nox_g"].mean(), "co2_g": g["co2_g"].mean(), "pmx_g": g["pmx_g"].mean(),
        "exposure_nox_density": g["exposure_nox_density"].mean(),
        "exposure_nox_sumo": g["exposure_nox_sumo"].mean(), "ev_share_m": g["ev_share_m"].mean(),
    }).reset_index()


def hindsight_share(summary: pd.DataFrame, against: str, bound: str = "hindsight",
                    column: str = "exposure_nox_density") -> tuple[pd.DataFrame, pd.DataFrame]:
    """The share of the hindsight bound's exposure reduction each strategy captures.

    Per trip: (ref − strategy) / (ref − bound) with ref the exposure under ``against``; 1 = as
    good as the bound, 0 = no better than the reference, < 0 = worse. Trips where the bound
    gains nothing over the reference (ref − bound ≤ 0) are left out and counted.

    Returns
    -------
    stats : DataFrame
        Per strategy: trips, trips_without_gain, median, q25, q75, min.
    per_trip : DataFrame
        trip_id, strategy, share.
    """
    ref = summary[summary["strategy"] == against].set_index("trip_id")[column]
    top = summary[summary["strategy"] == bound].set_index("trip_id")[column].reindex(ref.index)
    gain = ref - top
    ok = gain > 0
    rows, per = [], []
    for name, g in summary.groupby("strategy", sort=False):
        v = g.set_index("trip_id")[column].reindex(ref.index)
        m = ok & v.notna()
        share = (ref[m] - v[m]) / gain[m]
        per.append(pd.DataFrame({"trip_id": share.index, "strategy": name, "share": share.to_numpy()}))
        rows.append({"strategy": name, "against": against, "trips": int(m.sum()),
                     "trips_without_gain": int((~ok).sum()),
                     "median": float(share.median()) if len(share) else float("nan"),
                     "q25": float(share.quantile(0.25)) if len(share) else float("nan"),
                     "q75": float(share.quantile(0.75)) if len(share) else float("nan"),
                     "min": float(share.min()) if len(share) else float("nan")})
    per_trip = pd.concat(per, ignore_index=True) if per else pd.DataFrame(columns=["trip_id", "strategy", "share"])
    return pd.DataFrame(rows), per_trip
