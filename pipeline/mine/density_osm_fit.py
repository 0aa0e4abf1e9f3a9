"""Calibrating and evaluating the OSM density proxy against real hourly counters (Dublin).

Targets: each counter's mean persons per hour of day (:func:`pipeline.mine.footfall.hourly_profiles`)
on the segment it stands at (nearest segment, as :func:`pipeline.mine.density.kernel_weights`
places it). Features: the proxy's F_sk on that segment (:func:`pipeline.mine.density_osm.place_features`).

The fit (:func:`fit_profile`) alternates two non-negative least-squares problems
(:func:`scipy.optimize.nnls`) over the training counters' counter × hour cells:

1. scales β_k with the day shapes P_k fixed (one number per kind, all hours pooled);
2. per hour h, B_·h free but shrunk towards β_k P_k(h) (ridge rows of weight ``shrink`` in
   persons units), so that 20 counters cannot bend 8 kinds × 24 hours at will.

Evaluation (:func:`evaluate`): Spearman's rank correlation between the proxy and the counts on
counter segments × hours, (a) in sample (fitted on all counters), (b) held out: every counter
predicted by a fit that never saw it (``folds``-fold split of the counters, pooled), and the
same between counters (their daily totals), with the day shape alone as the baseline (one
mean profile for every counter: what the OSM places add to it).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.optimize import nnls
from scipy.stats import spearmanr

from pipeline.mine import footfall
from pipeline.mine.density_osm import KINDS, PRIOR_PROFILES, Profile


@dataclass
class CounterData:
    """Counters on the network: features of their segment and their mean day."""

    counters: list[str]
    segment: list[str]
    features: np.ndarray      # counters x kinds
    counts: np.ndarray        # counters x 24 (NaN = hour never read)


def counter_data(con, footfall_csv: Path, locations_csv: Path, features: pd.DataFrame,
                 max_distance_m: float = 50.0) -> CounterData:
    """The counters standing within ``max_distance_m`` of a segment, their segment's F and mean day."""
    from pipeline.mine.density import kernel_weights

    wide, _ = footfall.read_footfall(footfall_csv)
    locs, _ = footfall.read_locations(locations_csv)
    pairs, _, _ = footfall.match_counters(list(wide.columns), list(locs["name"]))
    wide = wide[list(pairs)].rename(columns=pairs)
    day, _ = footfall.hourly_profiles(wide)
    pts = locs[locs["name"].isin(pairs.values())].rename(columns={"name": "counter"})
    _, near = kernel_weights(con, pts)
    near = near[near["distance_m"].notna() & (near["distance_m"] <= max_distance_m)]
    near = near[near["nearest_segment_id"].isin(features.index)]
    grid = day.pivot_table(index="counter", columns="hour", values="persons").reindex(columns=range(24))
    keep = [c for c in near["counter"] if c in grid.index]
    seg = near.set_index("counter").loc[keep, "nearest_segment_id"].tolist()
    return CounterData(keep, seg, features.loc[seg, list(KINDS)].to_numpy(float), grid.loc[keep].to_numpy(float))


def fit_profile(F: np.ndarray, Y: np.ndarray, shrink: float = 1.0, iters: int = 6) -> Profile:
    """B (24 x kinds) from counter features ``F`` (n x K) and mean days ``Y`` (n x 24, NaN skipped)."""
    P = np.array([PRIOR_PROFILES[k] for k in KINDS]).T          # 24 x K
    ok = np.isfinite(Y)
    beta = np.ones(len(KINDS))
    B = P * beta
    scale = np.sqrt(max(ok.sum(axis=0).mean(), 1.0)) * np.maximum(F.mean(axis=0), 1e-6)
    for _ in range(iters):
        # 1. β with the current shapes (B / β as the shape where β > 0, else the prior).
        shape = np.where(beta > 0, B / np.where(beta > 0, beta, 1.0), P)
        rows = [(F[i] * shape[h], Y[i, h]) for i in range(len(F)) for h in range(24) if ok[i, h]]
        A = np.array([r[0] for r in rows])
        beta, _ = nnls(A, np.array([r[1] for r in rows]))
        B0 = shape * beta
        # 2. each hour's B, shrunk towards β P(h)
        for h in range(24):
            m = ok[:, h]
            R = np.sqrt(shrink) * np.diag(scale)
            A = np.vstack([F[m], R])
            b = np.concatenate([Y[m, h], R @ B0[h]])
            B[h], _ = nnls(A, b)
    return Profile(pd.DataFrame(B, columns=list(KINDS)), "fit")


def _rho(a: np.ndarray, b: np.ndarray) -> float:
    ok = np.isfinite(a) & np.isfinite(b)
    return float(spearmanr(a[ok], b[ok]).statistic) if ok.sum() > 2 else float("nan")


def predict(profile: Profile, F: np.ndarray) -> np.ndarray:
    """Counters x 24 proxy values."""
    return F @ profile.b[list(KINDS)].to_numpy().T


def evaluate(cd: CounterData, folds: int = 5, shrink: float = 1.0, seed: int = 0) -> dict:
    """Spearman of proxy vs counts, in sample and on held-out counters (see the module docstring)."""
    Y, F = cd.counts, cd.features
    n = len(cd.counters)
    full = fit_profile(F, Y, shrink)
    pred_in = predict(full, F)
    rng = np.random.default_rng(seed)
    order = rng.permutation(n)
    pred_out = np.full_like(Y, np.nan)
    shape_out = np.full_like(Y, np.nan)
    for k in range(folds):
        test = order[k::folds]
        train = np.setdiff1d(order, test)
        prof = fit_profile(F[train], Y[train], shrink)
        pred_out[test] = predict(prof, F[test])
        shape_out[test] = np.nanmean(Y[train], axis=0)   # baseline: the training counters' mean day
    tot = lambda M: np.nansum(M, axis=1)  # noqa: E731
    return {
        "counters": n, "cells": int(np.isfinite(Y).sum()), "folds": folds, "shrink": shrink,
        "spearman_cells_in_sample": _rho(pred_in.ravel(), Y.ravel()),
        "spearman_cells_held_out": _rho(pred_out.ravel(), Y.ravel()),
        "spearman_cells_day_shape_only_held_out": _rho(shape_out.ravel(), Y.ravel()),
        "spearman_counters_in_sample": _rho(tot(pred_in), tot(Y)),
        "spearman_counters_held_out": _rho(tot(pred_out), tot(Y)),
        "spearman_within_counter_hours_held_out": float(np.nanmedian(
            [_rho(pred_out[i], Y[i]) for i in range(n)])),
        "profile": full,
    }


def plan_exposure(pdata, plan_density: dict, score_density: dict, budget_kwh: float, hours) -> dict:
    """Planning-level comparison: Problem 1 from the routes' common origin, planned on
    ``plan_density``, scored on ``score_density`` (both segment -> 24 persons per hour).

    Score of a plan x at hour h (the exposure the planner minimises, in its own units)::

        exposure(x) = Σ_s p_s ē_s d_s(h) (1 - x_s)     (d from ``score_density``)

    i.e. the expected petrol kWh-equivalent driven where pedestrians are, weighted by the
    real counts. Returned per hour and summed: None-Opt (one common fraction E / Σ p ē_max),
    the plan on the scoring density itself (best the planner can do) and the plan on
    ``plan_density``; reductions are 1 - exposure / exposure(None-Opt).
    """
    from pipeline.validate.strategies import forecast, plan

    origins = {}
    for _, segs, c in pdata.routes:
        origins[segs[0]] = origins.get(segs[0], 0.0) + c
    rows = []
    for origin in origins:
        fc = forecast(pdata.index, origin, None)
        if fc is None:
            continue
        e = pdata.energy(fc.segs, "mean")
        need = float(fc.p @ pdata.energy(fc.segs, "max"))
        for h in hours:
            d_true = np.array([float(score_density[s][h]) if s in score_density else 0.0 for s in fc.segs])
            if (d_true * fc.p * e).sum() <= 0:
                continue
            score = lambda x: float((fc.p * e * d_true * (1 - x)).sum())  # noqa: E731
            x_none = np.full(len(e), min(1.0, budget_kwh / need) if need > 0 else 1.0)
            x_best = plan(replace(pdata, density=score_density), "expected", "mean", fc, budget_kwh, h)
            x_proxy = plan(replace(pdata, density=plan_density), "expected", "mean", fc, budget_kwh, h)
            rows.append({"origin": origin, "hour": h, "none_opt": score(x_none), "plan_on_counters": score(x_best),
                         "plan_on_proxy": score(x_proxy), "weight": origins[origin]})
    df = pd.DataFrame(rows)
    if df.empty:
        return {"cells": 0}
    tot = df[["none_opt", "plan_on_counters", "plan_on_proxy"]].sum()
    red_c = 1 - tot["plan_on_counters"] / tot["none_opt"]
    red_p = 1 - tot["plan_on_proxy"] / tot["none_opt"]
    return {"cells": int(len(df)), "origins": int(df["origin"].nunique()), "hours": list(hours),
            "reduction_plan_on_counters": float(red_c), "reduction_plan_on_proxy": float(red_p),
            "share_of_counter_plan_reduction": float(red_p / red_c) if red_c > 0 else float("nan"),
            "per_hour": df.groupby("hour")[["none_opt", "plan_on_counters", "plan_on_proxy"]].sum().round(4)
            .reset_index().to_dict("records")}
