"""The report's first screen in words: the answer in one sentence, and every check as a sentence.

:func:`headline` says how much the policy the car runs (``shipped``: the exported file read by
``pipeline/vehicle.py``) cut pedestrian exposure against None-Opt and charge-depleting, what
share of the hindsight bound (``hindsight``: true route, realised energies) that is, and how
often it overran the budget. Until a validation run holds those strategies, the best planning
strategy of the run stands in for ``shipped`` and the oracle (true route, forecast energies)
for ``hindsight``, and the sentence names the stand-ins.

:func:`check_sentences` turns the paper's qualitative checks (the dicts of
``pipeline.validate.stage``) into one readable sentence each, with the numbers behind it:
no raw dict, no NaN.
"""

from __future__ import annotations

import math

from pipeline.validate.strategies import STRATEGIES

#: Strategies that plan online from the forecast: candidates to stand in for ``shipped``.
PLANNERS = ("average", "robust", "max", "flow")
LABELS = {**STRATEGIES, "shipped": "the shipped policy (exported file, as on the car)",
          "hindsight": "the hindsight bound (true route and realised energies)"}


def _label(name: str) -> str:
    return LABELS.get(name, name)


def _num(v) -> float | None:
    try:
        v = float(v)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def _pct(v) -> str:
    v = _num(v)
    return "n/a" if v is None else f"{100 * v:.0f}\u00a0%"   # no line break inside "22 %"


def _medians(out: dict, key: str) -> dict[str, dict]:
    return {r["strategy"]: r for r in out.get(key, []) if _num(r.get("median")) is not None}


def pick_policy(out: dict) -> tuple[str, str | None]:
    """(strategy reported as the shipped policy, note when it is a stand-in)."""
    names = [r["strategy"] for r in out.get("table", [])]
    if "shipped" in names:
        return "shipped", None
    red = _medians(out, "reduction_vs_none_opt")
    cands = [s for s in PLANNERS if s in names]
    if not cands:
        return (names[0] if names else "average"), "no planning strategy was validated"
    best = max(cands, key=lambda s: _num(red.get(s, {}).get("median")) if s in red else -math.inf)
    return best, (f"no 'shipped' rows in this validation yet: {_label(best)}, the best planning strategy "
                  f"of the run, stands in for it")


def pick_bound(out: dict) -> tuple[str | None, str | None]:
    """(strategy used as the hindsight bound, note when it is a stand-in)."""
    names = {r["strategy"] for r in out.get("table", [])}
    if "hindsight" in names:
        return "hindsight", None
    if "oracle" in names:
        return "oracle", "the oracle (true route, forecast energies) stands in for the hindsight bound"
    return None, None


def _mean_exposure(out: dict, name: str) -> float | None:
    for r in out.get("table", []):
        if r["strategy"] == name:
            return _num(r.get("exposure_nox_density"))
    return None


def headline(out: dict) -> str:
    """The answer in one sentence (plain text; see the module docstring)."""
    pol, note = pick_policy(out)
    n = out.get("held_out_trips", 0)
    row = next((r for r in out.get("table", []) if r["strategy"] == pol), None)
    if row is None:
        return f"No validated trips to report on ({n} held-out trips replayed)."
    who = _label(pol) if note is None else f"{_label(pol)} (standing in for the shipped policy, not validated yet)"
    meds, iqrs, zero = [], [], []
    for key, ref in (("reduction_vs_none_opt", "None-Opt"), ("reduction_vs_depleting", "charge-depleting")):
        r = _medians(out, key).get(pol)
        if r is None:
            zero.append(ref)
        else:
            worse = " (more exposure, not less)" if _num(r["median"]) < 0 else ""
            meds.append(f"{_pct(r['median'])} against {ref}{worse}")
            iqrs.append(f"{_pct(r['q25'])} to {_pct(r['q75'])}")
    if meds:
        sentence = (f"On {n} held-out trips, {who} cut pedestrian exposure to exhaust by {' and '.join(meds)} "
                    f"(per-trip medians; IQR {' and '.join(iqrs)})")
        if zero:
            sentence += f", against {zero[0]} it cannot be measured (its exposure was 0 on every trip)"
    else:
        sentence = (f"On {n} held-out trips the exposure reduction of {who} cannot be measured: "
                    f"{' and '.join(zero)} left no exhaust where the model puts pedestrians on any trip "
                    f"(the budget covers the trips, or nobody walks on their streets)")
    bound, bnote = pick_bound(out)
    bname = _label(bound) if bound is None or bnote is None else (
        f"the {STRATEGIES.get(bound, bound).split(' (')[0].lower()} (true route, forecast energies; standing in for "
        f"the hindsight bound)")
    e_ref, e_pol = _mean_exposure(out, "none_opt"), _mean_exposure(out, pol)
    e_bnd = _mean_exposure(out, bound) if bound else None
    g = lambda e: f"{e / 1000:.1f}"  # noqa: E731 - mg NOx x persons/h -> g
    # The share as the goal counts it: per trip, then the median over trips (the table's column);
    # the ratio of mean exposures below is only for the oracle standing in for the bound.
    per_trip = _medians(out, "hindsight_share_vs_none_opt").get(pol) if bound == "hindsight" else None
    if per_trip is not None and None not in (e_ref, e_pol, e_bnd):
        sentence += (f"; that is a median {_pct(per_trip['median'])} per trip of the reduction {bname} reaches "
                     f"(IQR {_pct(per_trip['q25'])} to {_pct(per_trip['q75'])}; mean exposure {g(e_pol)} vs "
                     f"{g(e_bnd)} g NOx × persons/h, None-Opt {g(e_ref)})")
    elif None not in (e_ref, e_pol, e_bnd) and e_ref - e_bnd > 0 and e_bnd <= e_pol:
        share = (e_ref - e_pol) / (e_ref - e_bnd)
        sentence += (f"; that is {_pct(share)} of the reduction {bname} reaches (mean exposure {g(e_pol)} vs "
                     f"{g(e_bnd)} g NOx × persons/h, None-Opt {g(e_ref)})")
    elif None not in (e_ref, e_pol, e_bnd):
        sentence += (f"; {bname} is no bound on this run (mean exposure {g(e_bnd)} g NOx × persons/h, not below "
                     f"the policy's {g(e_pol)}), so no share of it is given")
    elif bound is None:
        sentence += "; no hindsight bound was run, so the share of it captured is not known yet"
    over, trips = int(row.get("overruns", 0) or 0), int(row.get("trips", 0) or 0)
    budget = _num(out.get("budget_kwh"))
    if over:
        sentence += (f"; it overran the {budget:g} kWh budget on {over} of {trips} trips "
                     f"(by at most {1000 * (_num(row.get('max_overrun_kwh')) or 0):.1f} Wh).")
    else:
        sentence += f"; it kept the {budget:g} kWh budget on all {trips} trips."
    return sentence


def check_sentences(checks: dict) -> list[tuple[str, bool, str]]:
    """(check name, holds, one readable sentence with its numbers) per check."""
    out = []
    for name, v in checks.items():
        holds = bool(v.get("holds"))
        out.append((name, holds, _sentence(name, v, holds)))
    return out


def _sentence(name: str, v: dict, holds: bool) -> str:
    g = lambda k: _num(v.get(k))  # noqa: E731
    if name == "ev_to_dense_segments":
        rho = g("spearman_density_x")
        corr = f" (rank correlation of d_s and planned x: {rho:.2f})" if rho is not None else ""
        verdict = "more" if holds else "not more"
        return (f"Average-Forecast drives {_pct(g('ev_share_dense'))} of the metres on the denser half of its "
                f"segments electric and {_pct(g('ev_share_sparse'))} on the sparser half: {verdict} where more "
                f"people are{corr}.")
    if name == "average_spends_budget":
        return (f"Average-Forecast uses a median {_pct(g('median_used_over_budget'))} of the budget per trip "
                f"(IQR {_pct(g('q25'))} to {_pct(g('q75'))}); the paper has it spend it all (within 10 %)"
                + ("." if holds else f": {'short of' if (g('median_used_over_budget') or 0) < 1 else 'beyond'} that."))
    if name == "max_objective_below_average":
        s = (f"Max-Forecast's realised objective (Σ d_s × EV kWh) is {g('max') or 0:.3g} against Average-Forecast's "
             f"{g('average') or 0:.3g}, spending {g('max_kwh') or 0:.3f} vs {g('average_kwh') or 0:.3f} kWh per trip")
        return s + (f"; {v['why']}." if not holds and v.get("why") else ".")
    if name == "robust_conservative_on_worst_route":
        return (f"On the most energy-hungry stored route ({v.get('route')}) Robust used {g('robust_kwh') or 0:.3f} kWh "
                f"and Average-Forecast {g('average_kwh') or 0:.3f} kWh (clean-air factor {g('robust_clean_air') or 0:.0f} "
                f"vs {g('average_clean_air') or 0:.0f}): Robust is {'the' if holds else 'not the'} more careful one.")
    nums = ", ".join(f"{k.replace('_', ' ')} {x:.3g}" for k, x in ((k, _num(x)) for k, x in v.items()
                                                                  if k not in ("holds", "why")) if x is not None)
    return f"{name.replace('_', ' ')}: {'holds' if holds else 'does not hold'} ({nums})." + (
        f" {v['why']}." if v.get("why") else "")
