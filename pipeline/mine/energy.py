"""ē_s: electric energy per segment, from the aligned CAN signals over matched traversals.

For every matched traversal (``matched_segments`` t_enter .. t_exit) the HV battery energy
is ∫ V·I dt over the decoded signals (``can_signals`` on its 1 Hz grid; ``hv_power_kw``
when the decoder computed it, else ``hv_voltage_v * hv_current_a``; positive = the battery
is discharged). Only traversals driven electrically count towards ē_s: every signal sample
inside the window has the engine off (``engine_running = false``; ``ev_mode`` when the engine
state is NULL — ingest's ``ev_mode`` also requires motion, and a car waiting at a light in
EV mode is still driving electrically); a sample whose mode is unknown disqualifies it. Partly driven end
segments (``fraction`` below ``min_fraction``) and windows the signals do not cover without
gaps are left out too: they would bias the mean downwards.

Per segment the stats are n, mean (the paper's "Average-Forecast"), max ("Max-Forecast"),
p90 and std. A segment the vehicle drove but never electrically gets a model estimate
(``source = 'model'``, ``n = 0``): least squares of mean energy on segment length, length ×
speed² (aerodynamic/inertial share) and length × road class, fitted on the observed segments.
"""

from __future__ import annotations

import duckdb
import numpy as np
import pandas as pd

from pipeline.db import insert_frame, table_exists

#: Traversals covering less of their segment than this are not used for ē_s.
DEFAULT_MIN_FRACTION = 0.9

#: Largest step between two signal samples still integrated across (seconds).
MAX_GAP_S = 2.5

#: Fewest observed segments of a road class before the class gets its own coefficient.
MIN_CLASS_SEGMENTS = 3


def hv_signals(con: duckdb.DuckDBPyConnection, vehicle: str) -> pd.DataFrame:
    """The vehicle's 1 Hz grid as the energy models read it: ``t`` (s), HV power ``p_kw``
    (V·I where no power signal), ``ev`` (engine off or EV mode) and ``speed_kmh``, by time."""
    return con.execute(
        """SELECT epoch_us(t) / 1e6 AS t,
                  coalesce(hv_power_kw, hv_voltage_v * hv_current_a / 1000.0) AS p_kw,
                  coalesce(NOT engine_running, ev_mode) AS ev,
                  speed_kmh
           FROM can_signals WHERE vehicle_id = ? ORDER BY t""",
        [vehicle],
    ).df()


def cumulative(t: np.ndarray, y: np.ndarray, ok_step: np.ndarray) -> np.ndarray:
    """Trapezoid cumulative integral of y over t, not integrating across steps marked not ok."""
    inc = np.zeros_like(t)
    if len(t) > 1:
        inc[1:] = np.where(ok_step, 0.5 * (y[1:] + y[:-1]) * np.diff(t), 0.0)
    return np.cumsum(inc)


def traversal_energy(con: duckdb.DuckDBPyConnection, vehicle: str,
                     min_fraction: float = DEFAULT_MIN_FRACTION) -> pd.DataFrame:
    """Energy and mode of every matched traversal of ``vehicle``.

    Returns
    -------
    pandas.DataFrame
        trip_id, seq, segment_id, fraction, duration_s, kwh (battery energy used, kWh),
        mean_speed_kmh, covered (signals cover the window without gaps), electric
        (covered, entirely in EV mode and at least ``min_fraction`` of the segment).
    """
    ms = con.execute(
        """SELECT trip_id, seq, segment_id, coalesce(fraction, 1.0) AS fraction,
                  epoch_us(t_enter) / 1e6 AS a, epoch_us(t_exit) / 1e6 AS b
           FROM matched_segments
           WHERE vehicle_id = ? AND t_enter IS NOT NULL AND t_exit IS NOT NULL
           ORDER BY trip_id, seq""",
        [vehicle],
    ).df()
    sig = hv_signals(con, vehicle)
    cols = ["trip_id", "seq", "segment_id", "fraction", "duration_s", "kwh", "mean_speed_kmh", "covered", "electric"]
    if ms.empty or len(sig) < 2:
        return pd.DataFrame(columns=cols)
    t = sig["t"].to_numpy(float)
    p = sig["p_kw"].to_numpy(float)
    v = sig["speed_kmh"].to_numpy(float)
    known_p = ~np.isnan(p)
    step_ok = (np.diff(t) <= MAX_GAP_S) & known_p[1:] & known_p[:-1]
    energy_kj = cumulative(t, np.nan_to_num(p), step_ok)
    speed_int = cumulative(t, np.nan_to_num(v), np.diff(t) <= MAX_GAP_S)
    # A bad step (gap, unknown power) or a non-EV / unknown-mode sample inside the window
    # disqualifies it; counting them cumulatively makes each window test O(log n).
    bad_steps = np.concatenate([[0], np.cumsum(~step_ok)])
    ev = sig["ev"].astype("boolean").fillna(False).to_numpy(bool)
    non_ev = np.concatenate([[0], np.cumsum(~ev)])

    a = ms["a"].to_numpy(float)
    b = ms["b"].to_numpy(float)
    dur = b - a
    # Steps lo..hi-1 span the window: lo is the last sample at or before a, hi the first at or after b.
    lo = np.clip(np.searchsorted(t, a, "right") - 1, 0, len(t) - 1)
    hi = np.clip(np.searchsorted(t, b, "left"), 0, len(t) - 1)
    inside = (a >= t[0]) & (b <= t[-1]) & (dur > 0)
    covered = inside & (bad_steps[hi] - bad_steps[lo] == 0)
    # Mode samples at or after t_exit belong to the next segment (the switch happens there).
    all_ev = (non_ev[np.maximum(hi, lo + 1)] - non_ev[lo]) == 0
    kwh = (np.interp(b, t, energy_kj) - np.interp(a, t, energy_kj)) / 3600.0
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_v = np.where(dur > 0, (np.interp(b, t, speed_int) - np.interp(a, t, speed_int)) / dur, np.nan)
    out = ms[["trip_id", "seq", "segment_id", "fraction"]].copy()
    out["duration_s"] = dur
    out["kwh"] = np.where(covered, kwh, np.nan)
    out["mean_speed_kmh"] = np.where(inside, mean_v, np.nan)
    out["covered"] = covered
    out["electric"] = covered & all_ev & (ms["fraction"].to_numpy(float) >= min_fraction)
    return out[cols]


def observed_stats(trav: pd.DataFrame) -> pd.DataFrame:
    """n, mean, max, p90, std (population) of electric traversals per segment."""
    el = trav[trav["electric"]]
    if el.empty:
        return pd.DataFrame(columns=["segment_id", "n", "mean_kwh", "max_kwh", "p90_kwh", "std_kwh"])
    g = el.groupby("segment_id")["kwh"]
    st = pd.DataFrame({
        "n": g.size(),
        "mean_kwh": g.mean(),
        "max_kwh": g.max(),
        "p90_kwh": g.quantile(0.9),
        "std_kwh": g.std(ddof=0),
    }).reset_index()
    return st


def _design(L_km: np.ndarray, v: np.ndarray, cls: pd.Series, classes: list[str]) -> np.ndarray:
    cols = [L_km, L_km * (v / 50.0) ** 2]
    cols += [L_km * (cls.to_numpy() == c) for c in classes]
    return np.column_stack(cols).astype(float)


def median_ratio(num: pd.Series, den: pd.Series) -> float:
    """Median of num/den over the rows where both are finite and den > 0 (1.0 if none).

    A plain median over the ratio column is NaN as soon as one segment has a zero mean
    (regenerating downhill), and a NaN max_kwh then poisons every plan that uses it.
    """
    n, d = num.to_numpy(float), den.to_numpy(float)
    ok = np.isfinite(n) & np.isfinite(d) & (d > 0)
    return float(np.median(n[ok] / d[ok])) if ok.any() else 1.0


def model_stats(con: duckdb.DuckDBPyConnection, trav: pd.DataFrame, observed: pd.DataFrame) -> tuple[pd.DataFrame, dict]:
    """Model estimates for the driven segments that have no electric traversal.

    Returns
    -------
    (pandas.DataFrame, dict)
        Rows like :func:`observed_stats` with ``n = 0``, and facts about the fit
        (``n_fit``, ``r2``, ``features``).
    """
    driven = sorted(set(trav["segment_id"]) - set(observed["segment_id"]))
    info = {"n_fit": int(len(observed)), "r2": None, "features": ["length_km", "length_km*(v/50)^2"]}
    if not driven or observed.empty:
        return pd.DataFrame(columns=observed.columns), info
    if not table_exists(con, "segments"):
        return pd.DataFrame(columns=observed.columns), info
    seg = con.execute("SELECT segment_id, length_m, coalesce(highway, 'unknown') AS highway FROM segments").df()
    seg = seg.set_index("segment_id")
    speed = trav.groupby("segment_id")["mean_speed_kmh"].median()
    obs = observed[observed["segment_id"].isin(seg.index)].copy()
    todo = [s for s in driven if s in seg.index]
    if obs.empty or not todo:
        return pd.DataFrame(columns=observed.columns), info
    v_all = float(np.nanmedian(speed.to_numpy())) if speed.notna().any() else 30.0

    def feats(ids):
        L = seg.loc[ids, "length_m"].to_numpy(float) / 1000.0
        v = speed.reindex(ids).fillna(v_all).to_numpy(float)
        return L, v, seg.loc[ids, "highway"].reset_index(drop=True)

    Lo, vo, co = feats(list(obs["segment_id"]))
    counts = co.value_counts()
    classes = sorted(c for c, n in counts.items() if n >= MIN_CLASS_SEGMENTS)[1:]  # first class = baseline
    info["features"] += [f"length_km*[{c}]" for c in classes]
    y = obs["mean_kwh"].to_numpy(float)
    X = _design(Lo, vo, co, classes)
    if len(obs) >= X.shape[1] + 2:
        beta, *_ = np.linalg.lstsq(X, y, rcond=None)
        fit = X @ beta
        ss = float(((y - y.mean()) ** 2).sum())
        info["r2"] = (1.0 - float(((y - fit) ** 2).sum()) / ss) if ss > 0 else None
    else:  # too few observations for a regression: one energy-per-km rate
        beta = np.zeros(X.shape[1])
        beta[0] = y.sum() / max(Lo.sum(), 1e-9)
        info["features"] = ["length_km"]
    Lt, vt, ct = feats(todo)
    est = np.clip(_design(Lt, vt, ct, classes) @ beta, 0.0, None)
    ratio_max = median_ratio(obs["max_kwh"], obs["mean_kwh"])
    ratio_p90 = median_ratio(obs["p90_kwh"], obs["mean_kwh"])
    out = pd.DataFrame({
        "segment_id": todo, "n": 0, "mean_kwh": est,
        "max_kwh": est * max(ratio_max, 1.0), "p90_kwh": est * max(ratio_p90, 1.0), "std_kwh": np.nan,
    })
    return out, info


def segment_energy(con: duckdb.DuckDBPyConnection, vehicle: str,
                   min_fraction: float = DEFAULT_MIN_FRACTION) -> dict:
    """Recompute ``vehicle``'s rows of ``segment_energy`` (call inside a stage run).

    Returns
    -------
    dict
        traversals, electric_traversals, segments_observed, segments_model, model fit facts.
    """
    trav = traversal_energy(con, vehicle, min_fraction)
    obs = observed_stats(trav)
    mod, info = model_stats(con, trav, obs)
    con.execute("DELETE FROM segment_energy WHERE vehicle_id = ?", [vehicle])
    frames = []
    if not obs.empty:
        frames.append(obs.assign(source="observed"))
    if not mod.empty:
        frames.append(mod.assign(source="model"))
    if frames:
        df = pd.concat(frames, ignore_index=True).assign(vehicle_id=vehicle)
        df = df[["vehicle_id", "segment_id", "n", "mean_kwh", "max_kwh", "p90_kwh", "std_kwh", "source"]]
        df["n"] = df["n"].astype("int64")
        insert_frame(con, "segment_energy", df)
    return {
        "traversals": int(len(trav)),
        "electric_traversals": int(trav["electric"].sum()) if len(trav) else 0,
        "segments_observed": int(len(obs)),
        "segments_model": int(len(mod)),
        "model_r2": info["r2"],
        "model_features": info["features"],
    }
