"""Where the rest goes: a strategy's distance to the hindsight bound, split by cause.

Per held-out trip the bound's two extreme runs (:mod:`pipeline.validate.hindsight`) give, per
traversal of the true route, the realised EV energy cost c_s and avoided exposure g_s of driving
it electric. Every rung of a ladder of counterfactual plans is evaluated in that same realised
linear model — x_s of traversal s costs x_s·c_s and avoids x_s·g_s, and, driving in order, once
the budget is spent the rest is petrol (a car whose battery is empty):

====================  ==============================================================  =========
rung                  the plan                                                          exposure
====================  ==============================================================  =========
hindsight             the bound: true route, realised energies and exhaust, by pieces    E_H
per segment           the same with one electric share per traversal                     E_H'
realised exhaust      true route, the planner's predicted ē_s, realised exhaust          E_1
planner's weight      true route, predicted ē_s, the planner's weight w_s                E_2
strategy's x, linear  the x the strategy chose at each entry, on the true traversals     E_3
strategy, replayed    the strategy's replay in SUMO                                       E_S
====================  ==============================================================  =========

so that E_S − E_H = (E_1 − E_H') **energy realisation** (ē_s instead of what the trip cost)
+ (E_2 − E_1) **what is avoided** (the planner's weight instead of the trip's exhaust × d_s)
+ (E_3 − E_2) **route forecast** (not knowing the route: off the stored routes, the forecast's
spread and the budget-safety reserve it implies) + (E_S − E_3) + (E_H' − E_H) **execution**
(idling, the electric head first rather than the best pieces, mode switching and the other
runs' traffic: the replay against the linear model of its own x). The parts add up to the total exactly (a telescoping sum) and are reported
in points of the bound's reduction over None-Opt, (E − E_H) / (E_none_opt − E_H), so that
share captured + Σ parts = 1. The **density model** — d_s against the walkers SUMO counted — is
the share captured on walker-counted exposure minus that on d_s (a separate column: it compares
two metrics, it is not a rung of this one).
"""

from __future__ import annotations

import html

import numpy as np
import pandas as pd

from pipeline.plan.knowledge import WEIGHTS
from pipeline.validate import hindsight as hs
from pipeline.validate.metrics import hindsight_share

PARTS = ("energy_realisation", "what_is_avoided", "route_forecast", "execution")
COLUMN = "exposure_nox_density"


def evaluate(x: np.ndarray, cost: np.ndarray, gain: np.ndarray, room: float) -> tuple[float, float]:
    """(avoided, energy) of plan ``x`` in driving order in the realised linear model: each
    traversal takes as much of its x as the budget left allows (the rest petrol)."""
    avoided = used = 0.0
    for xs, c, g in zip(x, cost, gain):
        take = xs
        if c > 0 and used + xs * c > room:
            take = max(0.0, (room - used) / c)
        used += take * c
        avoided += take * g
    return avoided, used


def _policy_x(trav: pd.DataFrame, seg: pd.DataFrame) -> np.ndarray:
    """The strategy's x on the aligned traversals (matched by segment and occurrence)."""
    s = seg.reset_index(drop=True).copy()
    s["occ"] = s.groupby("segment_id").cumcount()
    xs = {(a, int(b)): float(x) for a, b, x in zip(s["segment_id"], s["occ"], s["x"])}
    return np.array([xs.get((a, int(b)), 0.0) for a, b in zip(trav["segment_id"], trav["occ"])])


def trip_ladder(trav: pd.DataFrame, budget_kwh: float, e_pred: np.ndarray, w_pred: np.ndarray) -> dict:
    """The strategy-independent rungs of one trip: E_H, E_1, E_2 and the realised model."""
    base = float(trav["elec_kwh_p"].sum())
    cost = (trav["elec_kwh_e"] - trav["elec_kwh_p"]).to_numpy(float)
    gain = (trav[f"{COLUMN}_p"] - trav[f"{COLUMN}_e"]).to_numpy(float)
    total = float(trav[f"{COLUMN}_p"].sum())
    room = budget_kwh - base
    rung = {}
    rung["hindsight"] = total - evaluate(hs.knapsack_x(cost, gain, room), cost, gain, room)[0]
    x1 = hs.knapsack_x(e_pred, gain, room)
    rung["realised_exhaust"] = total - evaluate(x1, cost, gain, room)[0]
    x2 = hs.knapsack_x(e_pred, w_pred, room)
    rung["planner_weight"] = total - evaluate(x2, cost, gain, room)[0]
    return {"rung": rung, "cost": cost, "gain": gain, "room": room, "total": total}


def breakdown(summary: pd.DataFrame, seg: pd.DataFrame, knowledge, budget_kwh: float,
              weight: str = "ev_energy") -> tuple[pd.DataFrame, pd.DataFrame]:
    """The split for every strategy and held-out trip with a bound.

    Parameters
    ----------
    summary, seg : DataFrame
        ``validation`` / ``validation_segments`` rows of one validate run.
    knowledge : pipeline.plan.knowledge.PlanKnowledge
        What the planner knew (the training trips): predicted ē_s and the weight w_s.
    weight : str
        The planner's weight (:data:`pipeline.plan.knowledge.WEIGHTS`).

    Returns
    -------
    per_trip : DataFrame
        trip_id, strategy, gap (E_S − E_H), ref_gain (E_none_opt − E_H), share, the rungs and the
        parts (in points of ref_gain), density_model.
    table : DataFrame
        Per strategy: trips, median share, mean of each part (means add up: mean share + Σ mean
        parts = 1), median density_model.
    """
    rows = []
    ref = summary[summary["strategy"] == "none_opt"].set_index("trip_id")
    walk = hindsight_share(summary, "none_opt", column="exposure_nox_sumo")[1]
    walk = {(t, s): v for t, s, v in zip(walk["trip_id"], walk["strategy"], walk["share"])}
    for tid, g in seg.groupby("trip_id", sort=False):
        ev, pe = g[g["strategy"] == hs.EV_RUN], g[g["strategy"] == hs.PETROL_RUN]
        if not len(ev) or not len(pe) or tid not in ref.index:
            continue
        trav = hs.align(ev.sort_values("seq"), pe.sort_values("seq"))
        if not len(trav):
            continue
        hour = int(summary.loc[summary["trip_id"] == tid, "hour"].iloc[0])
        segs = list(trav["segment_id"])
        lad = trip_ladder(trav, budget_kwh, knowledge.energy(segs, "mean"), WEIGHTS[weight](knowledge, segs, hour))
        # The bound itself (on pieces) where it was stored; the per-traversal optimum is the
        # ladder's first rung, and the difference is where in a segment the electric metres go.
        e_seg = lad["rung"]["hindsight"]
        row_h = summary[(summary["trip_id"] == tid) & (summary["strategy"] == hs.BOUND)]
        e_h = float(row_h[COLUMN].iloc[0]) if len(row_h) else e_seg
        ref_gain = float(ref.loc[tid, COLUMN]) - e_h
        if ref_gain <= 0:
            continue
        for name, gs in g.groupby("strategy", sort=False):
            if name in (hs.EV_RUN, hs.PETROL_RUN, hs.BOUND):
                continue
            row_s = summary[(summary["trip_id"] == tid) & (summary["strategy"] == name)]
            if not len(row_s):
                continue
            e_s = float(row_s[COLUMN].iloc[0])
            x3 = _policy_x(trav, gs.sort_values("seq"))
            e_3 = lad["total"] - evaluate(x3, lad["cost"], lad["gain"], lad["room"])[0]
            r = lad["rung"]
            parts = {"energy_realisation": r["realised_exhaust"] - e_seg,
                     "what_is_avoided": r["planner_weight"] - r["realised_exhaust"],
                     "route_forecast": e_3 - r["planner_weight"], "execution": (e_s - e_3) + (e_seg - e_h)}
            share = (float(ref.loc[tid, COLUMN]) - e_s) / ref_gain
            ws = walk.get((tid, name))
            rows.append({"trip_id": tid, "strategy": name, "gap": e_s - e_h, "ref_gain": ref_gain, "share": share,
                         "E_H": e_h, "E_H_segment": e_seg, "E_1": r["realised_exhaust"], "E_2": r["planner_weight"], "E_3": e_3, "E_S": e_s,
                         **{k: v / ref_gain for k, v in parts.items()},
                         "density_model": (ws - share) if ws is not None and np.isfinite(ws) else np.nan})
    per = pd.DataFrame(rows)
    if per.empty:
        return per, pd.DataFrame()
    g = per.groupby("strategy", sort=False)
    table = pd.DataFrame({"trips": g.size(), "share_median": g["share"].median(), "share_mean": g["share"].mean(),
                          **{f"{k}_mean": g[k].mean() for k in PARTS},
                          "density_model_median": g["density_model"].median()}).reset_index()
    return per, table


_PART_LABELS = {"energy_realisation": "energy realisation", "what_is_avoided": "what is avoided (weight)",
                "route_forecast": "route forecast + reserve", "execution": "execution (idling, head first, switching)"}


def figure(table: list[dict], path) -> object:
    """Stacked bars per strategy: mean share of the bound captured and the mean parts (they add
    up to 100 %)."""
    # matplotlib: start-up time; only the figures need it
    import matplotlib

    matplotlib.use("Agg")
    # matplotlib: start-up time; only the figures need it
    import matplotlib.pyplot as plt

    names = [r["strategy"] for r in table]
    fig, ax = plt.subplots(figsize=(10, 3.8))
    k = np.arange(len(names))
    pos, neg = np.zeros(len(names)), np.zeros(len(names))
    colours = ["#2ca02c", "#1f77b4", "#ff7f0e", "#9467bd", "#d62728"]
    for (key, label), c in zip([("share_mean", "captured"), *((f"{p}_mean", _PART_LABELS[p]) for p in PARTS)], colours):
        v = 100.0 * np.array([float(r.get(key) or 0.0) for r in table])
        base = np.where(v >= 0, pos, neg)
        ax.bar(k, v, 0.6, bottom=base, label=label, color=c)
        pos, neg = pos + np.clip(v, 0, None), neg + np.clip(v, None, 0)
    ax.axhline(100.0, color="k", lw=0.8, ls="--")
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_xticks(k, names, fontsize=8, rotation=20)
    ax.set_ylabel("% of the hindsight bound's reduction")
    ax.set_title("Where the distance to hindsight goes (mean over held-out trips, vs None-Opt)")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def report_html(out: dict) -> str:
    """The report's table of the split (empty without a bound)."""
    table = out.get("breakdown") or []
    if not table:
        return ""
    head = ("<tr><th>strategy</th><th>trips</th><th>share captured (median)</th><th>(mean)</th>"
            + "".join(f"<th>{html.escape(_PART_LABELS[p])}</th>" for p in PARTS)
            + "<th>density model (walkers − d_s, median)</th></tr>")

    def pct(v):
        return "–" if v is None or (isinstance(v, float) and not np.isfinite(v)) else f"{100 * v:.1f} %"

    rows = "".join(f"<tr><td>{html.escape(r['strategy'])}</td><td>{r['trips']}</td><td>{pct(r['share_median'])}</td>"
                   f"<td>{pct(r['share_mean'])}</td>" + "".join(f"<td>{pct(r[f'{p}_mean'])}</td>" for p in PARTS)
                   + f"<td>{pct(r['density_model_median'])}</td></tr>" for r in table)
    return ("<h2>Where the rest goes</h2><p>Distance to the hindsight bound in points of its reduction over "
            "None-Opt (exposure NOx × d_s), split by a ladder of counterfactual plans evaluated on the trip's "
            "realised per-segment energies and exhaust (pipeline/validate/breakdown.py); the mean share and the "
            f"mean parts add up to 100 %.</p><table>{head}{rows}</table>")
