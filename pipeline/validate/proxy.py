"""The OSM density proxy judged by what the planner does with it (``python -m bench density_osm``).

The proxy's fit (:mod:`pipeline.ingest.density.osm_fit`) is scored on ranks; here the question is
the one that matters to the car: planned on the proxy, how much of the exposure does Problem 1
avoid, measured on the real counters, next to a plan made on the counters themselves?
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pandas as pd

from pipeline.validate.strategies import forecast, plan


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
