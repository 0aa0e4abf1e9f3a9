"""The validate stage: replay held-out trips in SUMO under every strategy and compare them.

``validate(con, ...)`` picks the held-out trips (:mod:`pipeline.validate.data`), drives each
under every strategy in one libsumo simulation with walkers (:mod:`pipeline.validate.replay`),
re-planning at every segment entry (:mod:`pipeline.validate.strategies`), turns the steps into
metrics (:mod:`pipeline.validate.metrics`) stored in ``validation`` / ``validation_segments``,
and, with ``report_dir``, writes the HTML report (:mod:`pipeline.validate.report`).

Besides the held-out trips, the stored routes of the training store (up to
``ROUTE_REPLAYS``, the most energy-hungry first) are each driven once under Average-Forecast
and Robust, for the paper's Problem 2 figures (their rows have ``trip_id = 'route:<id>'`` and are
left out of the per-trip statistics).
"""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.db import insert_frame, stage_run
from pipeline.errors import KerbError
from pipeline.network import sumo_net_path, sumo_route_for_segments
from pipeline.plan.knowledge import WEIGHTS
from pipeline.plan.policy import DEFAULT_WEIGHT
from pipeline.progress import step, track
from pipeline.validate import data as vdata
from pipeline.validate import hindsight as hs
from pipeline.validate.breakdown import breakdown
from pipeline.validate.metrics import hindsight_share, reductions, run_summary, segment_table, strategy_table
from pipeline.validate.data import ROUTE_PREFIX
from pipeline.validate.record import StreamRecorder, signing_key
from pipeline.validate.replay import HeldOutTrip, replay_runs
from pipeline.validate.pieces import FractionIndex
from pipeline.validate.report import write_report
from pipeline.validate.strategies import STRATEGIES, Context, decide_fraction, ship

#: Every name ``--strategies`` accepts: the policies, and the hindsight bound (three more runs
#: per trip, :mod:`pipeline.validate.hindsight`).
KNOWN = [*STRATEGIES, hs.BOUND]

#: Stored routes replayed under Average-Forecast and Robust (Problem 2 figures).
ROUTE_REPLAYS = 4


def _route_trips(con, pdata, hour: int, strategies: list[str]) -> list[HeldOutTrip]:
    """The most energy-hungry stored routes as trips to drive under P1 and P2 (those of them
    among ``strategies``)."""
    names = tuple(s for s in ("average", "robust") if s in strategies)
    by_energy = sorted(pdata.routes, key=lambda r: -float(pdata.energy(r[1], "mean").sum()))
    out = []
    if not names:
        return []
    for k, (rid, segs, _) in enumerate(by_energy[:ROUTE_REPLAYS]):
        edges = sumo_route_for_segments(con, segs)
        if edges:  # rank first: the most energy-hungry route sorts first in the tables too
            out.append(HeldOutTrip(f"{ROUTE_PREFIX}{k + 1}:{rid}", list(segs), edges, hour, None, names))
    return out


#: Strategies the safety net guards when ``robust_net`` is on: Robust (under its reserve) and the
#: shipped policy, because the car runtime itself stops EV once the trip's energy is spent
#: (:mod:`pipeline.car`), so validating the file "as on the car" includes that guard.
SAFETY_NET = ("robust", "shipped")


def guarded_strategies(names, guard: bool, robust_net: bool) -> set[str] | bool:
    """Which replayed strategies run under the budget guard: all with ``guard``, else the
    :data:`SAFETY_NET` ones among ``names`` with ``robust_net``, else none (False)."""
    if guard:
        return set(names)
    if robust_net:
        return {n for n in SAFETY_NET if n in names}
    return False


def _checks(summary: pd.DataFrame, seg: pd.DataFrame, budget: float) -> dict:
    """The paper's qualitative results, measured (each with the numbers behind it)."""
    held = summary[~summary["trip_id"].str.startswith(ROUTE_PREFIX)]
    out: dict = {}
    av = seg[(seg["strategy"] == "average") & ~seg["trip_id"].str.startswith(ROUTE_PREFIX)]
    if len(av) > 3 and av["density"].nunique() > 1:
        dense = av["density"] > av["density"].median()
        share = lambda m: float(av.loc[m, "ev_m"].sum() / max(av.loc[m, "length_m"].sum(), 1e-9))  # noqa: E731
        out["ev_to_dense_segments"] = {"ev_share_dense": share(dense), "ev_share_sparse": share(~dense),
                                       "spearman_density_x": float(av["density"].rank().corr(av["x"].rank())),
                                       "holds": share(dense) > share(~dense)}
    g = held.groupby("strategy")
    if "average" in g.groups:
        used = g.get_group("average")["energy_used_kwh"] / budget
        out["average_spends_budget"] = {"median_used_over_budget": float(used.median()),
                                        "q25": float(used.quantile(0.25)), "q75": float(used.quantile(0.75)),
                                        "holds": bool(abs(used.median() - 1.0) <= 0.1)}
    if {"average", "max"} <= set(g.groups):
        a, m = g.get_group("average")["objective_realised"].mean(), g.get_group("max")["objective_realised"].mean()
        ua, um = g.get_group("average")["energy_used_kwh"].mean(), g.get_group("max")["energy_used_kwh"].mean()
        out["max_objective_below_average"] = {"average": float(a), "max": float(m), "holds": bool(m < a),
                                              "average_kwh": float(ua), "max_kwh": float(um)}
        if m >= a:
            out["max_objective_below_average"]["why"] = (
                f"re-planned at every entry from the energy actually left, Max-Forecast spends about the whole "
                f"budget too ({um:.3f} vs {ua:.3f} kWh), so its pessimism leaves no energy unused (the paper's "
                f"ordering is that of one plan scored with the mean energies, #7's planner bench)")
    rt = summary[summary["trip_id"].str.startswith(ROUTE_PREFIX)]
    if len(rt):
        worst = rt["trip_id"].iloc[0]
        w = rt[rt["trip_id"] == worst].set_index("strategy")
        if {"average", "robust"} <= set(w.index):
            out["robust_conservative_on_worst_route"] = {
                "route": worst, "average_kwh": float(w.loc["average", "energy_used_kwh"]),
                "robust_kwh": float(w.loc["robust", "energy_used_kwh"]),
                "average_clean_air": float(w.loc["average", "clean_air"]),
                "robust_clean_air": float(w.loc["robust", "clean_air"]),
                "holds": bool(w.loc["robust", "energy_used_kwh"] <= w.loc["average", "energy_used_kwh"])}
    return out


def validate(con, vehicle: str | None = None, trips: int = 50, report_dir: str | Path | None = None,
             budget_kwh: float = 0.22, seed: int = 0, strategies: list[str] | None = None,
             walker_scale: float = 1.0, walker_cap: int = 150, guard: bool = False,
             robust_net: bool = True, weight: str | None = None, record_streams: str | Path | None = None) -> dict:
    """Replay held-out trips under the strategies and store the comparison.

    Parameters
    ----------
    con : duckdb.DuckDBPyConnection
        Read-write; needs a built network with SUMO net, matched trips, mined tables.
    vehicle : str, optional
        Default: the only vehicle with matched trips.
    trips : int
        Held-out trips (the newest; at most half of the vehicle's trips).
    report_dir : path, optional
        Write ``report.html`` and the PNG figures there.
    budget_kwh : float
        EV energy budget per trip (the paper: 0.22 kWh = 5 % of 4.4 kWh).
    seed : int
        SUMO and walker seed (same seed, same runs).
    strategies : list of str, optional
        Subset of :data:`pipeline.validate.strategies.STRATEGIES` and ``hindsight`` (default
        all): ``hindsight`` drives every held-out trip all electric and all petrol and stores the
        bound (:mod:`pipeline.validate.hindsight`) and its replayed x.
    walker_scale, walker_cap : float, int
        Walkers added per run = scale × persons present on the route at the trip's hour, at most cap.
    guard : bool
        Budget guard for every strategy (petrol once the budget is spent, whatever the plan); off
        = the plans as they are, so that overruns show how well each strategy keeps its budget
        by itself.
    robust_net : bool
        The same guard for Robust and the shipped policy only (:data:`SAFETY_NET`), as a final
        safety net under their reserves; the car runtime applies it too (how often it acted, and
        the planned EV metres it cut, are reported: ``guard_cuts``).
    weight : str, optional
        The shipped policy's weight (:data:`pipeline.plan.knowledge.WEIGHTS`: ``ev_energy``,
        the paper's d_s·ē_s, or ``exhaust``, d_s × the segment's petrol NOx); default the
        export's, :data:`pipeline.plan.policy.DEFAULT_WEIGHT`.
    record_streams : path, optional
        Write the car's streams of every held-out ``shipped`` run there (NMEA at 1 Hz, the
        battery's energy feed, the replay's decisions) with the signed export the replay loaded
        (:mod:`pipeline.validate.record`), for ``kerb vehicle run``.

    Returns
    -------
    dict
        Counts, exposure reductions against None-Opt and charge-depleting (median, quartiles),
        overruns per strategy, the qualitative checks, replay speed, report path.
    """
    if budget_kwh <= 0:
        raise KerbError(f"--budget-kwh {budget_kwh}: must be > 0")
    asked = list(strategies or KNOWN)
    bad = [s for s in asked if s not in KNOWN]
    if bad:
        raise KerbError(f"unknown strategy {bad[0]!r} (known: {', '.join(KNOWN)})")
    names = [s for s in asked if s in STRATEGIES]
    if record_streams is not None and "shipped" not in names:
        raise KerbError("--record-streams records the shipped policy's runs: include 'shipped' in --strategies")

    weight = DEFAULT_WEIGHT if weight is None else weight
    if weight not in WEIGHTS:
        raise KerbError(f"--weight {weight!r}: unknown (known: {', '.join(WEIGHTS)})")
    bound = hs.BOUND in asked
    v = vdata.pick_vehicle(con, vehicle)
    net = sumo_net_path(con)
    train, held = vdata.split_trips(con, v, trips)
    step(f"validate {v}: {len({p.trip_id for p in train})} training trips, {len({p.trip_id for p in held})} held out")
    todo, skipped = vdata.held_out_trips(con, held)
    pdata = vdata.plan_data(con, v, train)
    hours = [t.hour for t in todo] or [12]
    routes = _route_trips(con, pdata, int(np.bincount(hours).argmax()), names)
    index = FractionIndex.from_db(con)
    ew = vdata.edge_weights(con, pdata.density)

    def density_of(s: str, h: int) -> float:
        return float(pdata.density[s][h]) if s in pdata.density else 0.0

    def walker_weight(e: str, h: int) -> float:
        return float(ew[e][h]) if e in ew else 0.0

    first_pos: dict[str, dict[str, int]] = {}
    car: dict = {}  # "shipped": the export of the training knowledge, loaded as the car loads it

    hind = hs.HindsightRuns(budget_kwh, density_of) if bound else None
    run_names = [hs.EV_RUN, hs.PETROL_RUN, *names, hs.REPLAY_RUN] if bound else names

    def decide(name, trip, seg, prefix, left):
        if name in hs.RUNS:
            return hind.decide(name, trip, seg, prefix)
        rest = None
        if name == "oracle":
            # The true rest of the route: from seg in the matched sequence; a segment SUMO drives
            # that the matcher did not list (a connector) is followed by the rest after the last
            # matched segment driven so far.
            pos = first_pos.setdefault(trip.trip_id, {s: i for i, s in reversed(list(enumerate(trip.segments)))})
            if seg in pos:
                rest = trip.segments[pos[seg]:]
            else:
                last = max((pos[s] for s in prefix if s in pos), default=-1)
                rest = [seg] + trip.segments[last + 1:]
        return decide_fraction(name, pdata, Context(seg, prefix, left, trip.hour, rest, car.get("file")))

    params = {"vehicle": v, "trips": trips, "budget_kwh": budget_kwh, "seed": seed, "strategies": asked,
              "walker_scale": walker_scale, "walker_cap": walker_cap, "guard": guard, "robust_net": robust_net,
              "weight": weight}
    recorder = None
    if record_streams is not None:
        recorder = StreamRecorder(record_streams, budget_kwh, {t.trip_id: t for t in todo})
        sk, pub = signing_key(recorder.dir)
    with stage_run(con, "validate", params) as rec:
        w0 = time.perf_counter()
        with tempfile.TemporaryDirectory(prefix="kerb_validate_") as tmp:
            if "shipped" in names:
                signed = {"key": sk, "budget_kwh": budget_kwh} if recorder is not None else {}
                car["file"], car["facts"] = ship(con, pdata, tmp, weight=weight, **signed)
                if recorder is not None:
                    recorder.keep_export(Path(car["facts"]["path"]), pub)
            n_runs = len(todo) * len(run_names) + sum(len(t.strategies) for t in routes)

            bar = iter(track(range(n_runs), "replaying", total=n_runs))
            # The guard never runs under the bound's runs (they are the extremes, and its x).
            runs, persons, facts = replay_runs(
                net, todo + routes, run_names, index, decide, budget_kwh=budget_kwh, seed=seed, work_dir=Path(tmp),
                density_of=density_of, walker_weight=walker_weight, walker_scale=walker_scale,
                walker_cap=walker_cap, guard=guarded_strategies(names, guard, robust_net),
                progress=lambda: next(bar, None), on_run=_each(hind.on_run if hind is not None else None,
                                                                  recorder.on_run if recorder is not None else None),
                schedule=hind.schedule if hind is not None else None,
                min_speed={"shipped": car["file"].ev_min_speed_ms} if "file" in car else None)
        wall = time.perf_counter() - w0
        segs = [segment_table(r, density_of, persons) for r in runs]
        if bound:
            rows, frames = hs.bound_rows(runs, segs, budget_kwh, density_of)
            names = [*names, hs.BOUND, hs.REPLAY_RUN, hs.EV_RUN, hs.PETROL_RUN]
        else:
            rows, frames = [], []
        seg = pd.concat([s for s in segs if len(s)], ignore_index=True) if any(len(s) for s in segs) else segs[0]
        summary = pd.DataFrame([run_summary(r, s, budget_kwh) for r, s in zip(runs, segs)] + rows)
        if frames:
            seg = pd.concat([seg, *frames], ignore_index=True)
        _write(con, rec.run_id, v, summary, seg, hs.piece_rows(runs, density_of) if bound else None)
        out = {
            "vehicle": v, "budget_kwh": budget_kwh, "seed": seed, "strategies": names, "guard": guard,
            "robust_net": robust_net and not guard,
            "training_trips": len({p.trip_id for p in train}), "held_out_trips": len(todo),
            "skipped_trips": skipped, "route_replays": [t.trip_id for t in routes],
            "robust_allowance": pdata.allowance.facts() if pdata.allowance is not None else None,
            "shipped_export": car.get("facts"),
            **summarise(summary, seg, names, budget_kwh),
        }
        out["replay"] = {**facts, **out["replay"], "stage_wall_s": round(wall, 2)}
        if recorder is not None:
            out["recorded_streams"] = recorder.finish()
        if bound:
            out["breakdown"], out["breakdown_trips"] = _split(summary, seg, pdata, budget_kwh, weight)
        rec.rows_in = len(todo)
        rec.rows_out = len(summary) + len(seg)
        rec.message = (f"{len(todo)} held-out trips x {len(names)} strategies, "
                       f"{out['runs_failed']} failed, {out['replay']['simulated_s']:.0f} simulated s")
    if report_dir is not None:  # after the commit: a failing report never loses the replay
        out["report"] = str(write_report(con, Path(report_dir), out, summary, seg, pdata, todo, budget_kwh))
    return out


def _each(*hooks):
    """One ``on_run`` calling every given hook (None when none is)."""
    hooks = [h for h in hooks if h]
    return (lambda run: [h(run) for h in hooks]) if hooks else None


def summarise(summary: pd.DataFrame, seg: pd.DataFrame, names: list[str], budget_kwh: float) -> dict:
    """Counts, reductions, overruns, the strategy table, the checks and the replay speed."""
    held_sum = summary[~summary["trip_id"].str.startswith(ROUTE_PREFIX)]
    # The bound's two extreme runs are inputs of the bound, not strategies (all electric
    # overruns by design): kept in the tables, left out of the comparison.
    held_sum = held_sum[~held_sum["strategy"].isin((hs.EV_RUN, hs.PETROL_RUN))]
    sim_s = float(summary["duration_s"].sum())
    drive_wall = float(summary["wall_s"].sum())
    return {
        "runs": len(summary), "runs_failed": int(summary["error"].notna().sum()),
        "runs_not_arrived": int((~summary["arrived"].astype(bool)).sum()),
        "reduction_vs_none_opt": _records(reductions(held_sum, "none_opt")) if "none_opt" in names else [],
        "reduction_vs_depleting": _records(reductions(held_sum, "depleting")) if "depleting" in names else [],
        # the share of the hindsight bound's reduction each strategy captures, per reference
        **{f"hindsight_share_vs_{ref}": _records(hindsight_share(held_sum, ref)[0])
           for ref in ("none_opt", "depleting") if ref in names and hs.BOUND in names},
        "budget_used": {k: {"median": float(g["energy_used_kwh"].median() / budget_kwh),
                            "q25": float(g["energy_used_kwh"].quantile(0.25) / budget_kwh),
                            "q75": float(g["energy_used_kwh"].quantile(0.75) / budget_kwh),
                            "max_overrun_wh": 1000.0 * float(g["overrun_kwh"].max()),
                            "over_1wh": int((g["overrun_kwh"] > 1e-3).sum())}
                        for k, g in held_sum.groupby("strategy")},
        "overruns": {k: int(g["overrun"].sum()) for k, g in held_sum.groupby("strategy")},
        "guard_cuts": {k: int(g["guard_cut"].fillna(False).astype(bool).sum()) if "guard_cut" in g else 0
                       for k, g in held_sum.groupby("strategy")},
        "guard_cut_ev_m": {k: round(float(g["guard_cut_ev_m"].fillna(0.0).sum()), 1) if "guard_cut_ev_m" in g else 0.0
                           for k, g in held_sum.groupby("strategy")},
        # trips where the tripped guard actually turned planned electric metres to petrol
        "guard_cuts_with_ev_lost": {k: int((g["guard_cut_ev_m"].fillna(0.0) > 0.5).sum()) if "guard_cut_ev_m" in g
                                    else 0 for k, g in held_sum.groupby("strategy")},
        "table": _records(strategy_table(held_sum)),
        "checks": _checks(summary, seg, budget_kwh),
        "replay": {"simulated_s": sim_s, "drive_wall_s": round(drive_wall, 2),
                   "sim_s_per_wall_s": round(sim_s / drive_wall, 1) if drive_wall > 0 else None},
    }


def rerender_report(con, report_dir: str | Path, vehicle: str | None = None) -> dict:
    """Write the report again from the stored ``validation`` tables of the last validate run
    (no SUMO): same held-out split and planner knowledge, recomputed from its parameters."""
    row = con.execute("SELECT params FROM runs WHERE stage = 'validate' AND status = 'ok' "
                      "ORDER BY run_id DESC LIMIT 1").fetchone()
    if row is None:
        raise KerbError("no finished validate run to report on (run `kerb validate` first)")

    p = json.loads(row[0])
    v = vehicle or p["vehicle"]
    summary = con.execute("SELECT * FROM validation WHERE vehicle_id = ? ORDER BY trip_id, strategy", [v]).df()
    seg = con.execute("SELECT * FROM validation_segments WHERE vehicle_id = ? ORDER BY trip_id, strategy, seq",
                      [v]).df()
    if summary.empty:
        raise KerbError(f"vehicle {v!r}: no rows in table 'validation'")
    order = {k: i for i, k in enumerate(STRATEGIES)}
    summary = summary.sort_values(["trip_id", "strategy"], key=lambda c: c.map(order) if c.name == "strategy" else c)
    train, held = vdata.split_trips(con, v, int(p["trips"]))
    todo, skipped = vdata.held_out_trips(con, held)
    pdata = vdata.plan_data(con, v, train)
    budget = float(p["budget_kwh"])
    names = [s for s in [*KNOWN, *hs.RUNS] if s in set(summary["strategy"])]
    out = {"vehicle": v, "budget_kwh": budget, "seed": p.get("seed"), "strategies": names, "guard": p.get("guard", False),
           "robust_net": bool(p.get("robust_net", False)) and not p.get("guard", False),
           "robust_allowance": pdata.allowance.facts() if pdata.allowance is not None else None,
           "training_trips": len({q.trip_id for q in train}), "held_out_trips": len(todo), "skipped_trips": skipped,
           "route_replays": sorted(set(t for t in summary["trip_id"] if t.startswith(ROUTE_PREFIX))),
           **summarise(summary, seg, names, budget)}
    if hs.BOUND in names:
        out["breakdown"], out["breakdown_trips"] = _split(summary, seg, pdata, budget, p.get("weight", "ev_energy"))
    out["report"] = str(write_report(con, Path(report_dir), out, summary, seg, pdata, todo, budget))
    return out


def _split(summary: pd.DataFrame, seg: pd.DataFrame, pdata, budget_kwh: float, weight: str) -> tuple[list, list]:
    """Where the distance to the hindsight bound goes (:mod:`pipeline.validate.breakdown`),
    per strategy and per trip, on the held-out trips."""
    held = ~summary["trip_id"].str.startswith(ROUTE_PREFIX)
    per, table = breakdown(summary[held], seg[~seg["trip_id"].str.startswith(ROUTE_PREFIX)], pdata, budget_kwh, weight)
    return _records(table), _records(per)


def _records(df: pd.DataFrame) -> list[dict]:
    return [{k: (None if isinstance(v, float) and np.isnan(v) else v) for k, v in r.items()}
            for r in df.to_dict("records")]


def _write(con, run_id: int, vehicle: str, summary: pd.DataFrame, seg: pd.DataFrame,
           pieces: pd.DataFrame | None = None) -> None:
    for table in ("validation", "validation_segments", "validation_pieces"):
        con.execute(f"DELETE FROM {table} WHERE vehicle_id = ?", [vehicle])
    _insert(con, "validation", summary.assign(run_id=run_id, vehicle_id=vehicle))
    if len(seg):
        _insert(con, "validation_segments", seg.assign(vehicle_id=vehicle))
    if pieces is not None and len(pieces):  # the all-EV / all-petrol pieces (offline evaluation)
        _insert(con, "validation_pieces", pieces.assign(vehicle_id=vehicle))


def _insert(con, table: str, df: pd.DataFrame) -> None:
    """Append ``df``'s columns of ``table`` (in the table's order) to it."""
    cols = [r[0] for r in con.execute(f"DESCRIBE {table}").fetchall()]
    insert_frame(con, table, df[cols])
