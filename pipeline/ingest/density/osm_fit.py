"""Calibrating and evaluating the OSM density proxy against real hourly counters (Dublin).

Targets: each counter's mean persons per hour of day (:func:`pipeline.ingest.density.footfall.hourly_profiles`)
on the segment it stands at (nearest segment, as :func:`pipeline.ingest.density.stage.kernel_weights`
places it). Features: the proxy's F_sk on that segment (:func:`pipeline.ingest.density.osm.place_features`).

The fit (:func:`fit_profile`) keeps the documented day shapes P_k and scales them: one
non-negative β_k per kind (:func:`scipy.optimize.nnls` over the training counters' counter ×
hour cells), shrunk towards a common scale for all kinds so that a handful of counters cannot
hand the whole city to the one kind that happens to stand next to the busiest of them.

Evaluation (:func:`evaluate`): Spearman's rank correlation between the proxy and the counts on
counter segments × hours, (a) in sample (fitted on all counters), (b) held out: every counter
predicted by a fit that never saw it (``folds``-fold split of the counters, pooled), and the
same between counters (their daily totals), with the day shape alone as the baseline (one
mean profile for every counter: what the OSM places add to it).

Whether the proxy plans as well as the counters would is judged by the planner itself:
:func:`pipeline.validate.proxy.plan_exposure`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.optimize import nnls
from scipy.stats import spearmanr

from pipeline.ingest.density import footfall
from pipeline.ingest.density.osm import KINDS, PRIOR_PROFILES, Profile
from pipeline.ingest.density.stage import kernel_weights


#: Pull of the per-kind scales towards one common scale (data = 1). Chosen among 0.01, 0.1, 1
#: and 10 by the held-out Spearman on Dublin (0.579, 0.579, 0.576, 0.588): the most even one.
SHRINK = 10.0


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


def fit_profile(F: np.ndarray, Y: np.ndarray, shrink: float = SHRINK) -> Profile:
    """B (24 x kinds) = β_k P_k(h) from counter features ``F`` (n x K) and mean days ``Y``
    (n x 24, NaN skipped): the prior day shapes P_k kept, one non-negative scale β_k per kind.

    Twenty counters cannot tell eight kinds apart reliably (plain NNLS puts everything on the
    two or three kinds that happen to sit next to the busiest counters), so β is shrunk
    towards one common scale g (all kinds alike, per place normalised by the kind's mean
    column): ``shrink`` = weight of that pull relative to the data.
    """
    P = np.array([PRIOR_PROFILES[k] for k in KINDS]).T          # 24 x K
    ok = np.isfinite(Y)
    ci, hi = np.nonzero(ok)
    X = F[ci] * P[hi]                                            # cells x K
    y = Y[ci, hi]
    col = X.mean(axis=0)
    col = np.where(col > 0, col, 1.0)
    Z = X / col
    z1 = Z.sum(axis=1)
    g = float(z1 @ y / (z1 @ z1)) if (z1 @ z1) > 0 else 0.0     # one common scale
    c = np.sqrt(shrink * len(y) / len(KINDS)) * float(np.sqrt(np.mean(z1**2))) / len(KINDS)
    A = np.vstack([Z, c * np.eye(len(KINDS))])
    b = np.concatenate([y, np.full(len(KINDS), c * g)])
    theta, _ = nnls(A, b)
    beta = theta / col
    return Profile(pd.DataFrame(P * beta, columns=list(KINDS)), "fit")


def _rho(a: np.ndarray, b: np.ndarray) -> float:
    ok = np.isfinite(a) & np.isfinite(b)
    return float(spearmanr(a[ok], b[ok]).statistic) if ok.sum() > 2 else float("nan")


def predict(profile: Profile, F: np.ndarray) -> np.ndarray:
    """Counters x 24 proxy values."""
    return F @ profile.b[list(KINDS)].to_numpy().T


def evaluate(cd: CounterData, folds: int = 5, shrink: float = SHRINK, seed: int = 0) -> dict:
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
