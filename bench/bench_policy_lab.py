"""Offline policy lab: score the car's decision rule on held-out trips without SUMO.

A validated database (``kerb validate ... --strategies ...,hindsight``) holds, per held-out trip,
what its **all-electric** and **all-petrol** replays realised per traversal (EV kWh, NOx × d_s =
exposure; ``validation_segments`` rows of the runs ``all_ev`` / ``all_petrol``, aligned by
:func:`pipeline.validate.hindsight.align`). The lab drives each trip's true traversal sequence
(the one SUMO drove) through a strategy's decision rule — the shipped policy from the exported
file read by :class:`pipeline.vehicle.Trip` as on the car, or a reference strategy of
:func:`pipeline.validate.strategies.decide_fraction` — on those realised energies, with the
car's budget guard (no more electric energy than is left; as in ``kerb validate`` for the shipped
policy and Robust only), and composes each traversal's energy
and exposure linearly between its two extremes:

    e = e_P + x·(e_E − e_P),   exposure = w_P + x·(w_E − w_P).

It reports the columns of ``kerb validate``: trips over the budget by more than 1 Wh, budget
used, the exposure reduction against None-Opt (composed the same way) and the share of the
hindsight bound's reduction (the bound as the validate run stored it, row ``hindsight``, on 10
pieces per traversal); row ``hindsight_per_segment`` is the exact optimum with one x per traversal
in the lab's composition, the most any per-segment policy can reach there.

What the composition leaves out (so the lab ranks policies, the replay confirms them): the
electric idling of a stop and the head-first execution (the head of a segment after a junction
holds more than its share of the NOx), and the replay's run-to-run differences in traffic.
``python -m bench policy_lab`` also prints the lab's figures for the reference strategies beside
the same strategies as the validate run replayed them (the check of the lab itself).

Environment: ``KERB_LAB_DB`` (default: the headline copy ``bench/out/val_dublin_core_seed4_t160_validated.duckdb``),
``KERB_LAB_VARIANTS`` (comma-separated names of :data:`VARIANTS`, default all), ``KERB_LAB_REFS``
(reference strategies, default ``none_opt,depleting,robust``), ``KERB_LAB_ROUTE_KNOWN=1`` (also the
route lever's ceiling: the default policy told each trip's own route, row ``route_known``; and the
forecast's ceiling: its trie built from every trip of the history, held-out ones included, row
``distribution_known``).

Step level (``KERB_LAB_STEPS=PATH.parquet``): the execution inside a segment. The held-out trips'
all-electric and all-petrol runs, step by step (replayed once in libsumo from the database's
validate parameters and kept in PATH; a few minutes), drive the default policy's file as the
replay executes it — head first, one step early, the guard — with each minimum electric speed
of ``KERB_LAB_MIN_SPEEDS`` (m/s, default ``0,0.5,1,2,3,5``: petrol below it,
:func:`pipeline.vehicle.electric_now`), for each variant of ``KERB_LAB_STEP_VARIANTS`` (names of
:data:`VARIANTS`, default ``default``). Rows ``steps_[variant_]v<speed>``, beside the step-level
reference strategies (``steps_none_opt`` ...), scored on the same steps; ``steps_best_window_v*``:
the default file with each partial segment's electric stretch placed where it pays most in
hindsight (:func:`pipeline.validate.offline.best_window`, the ceiling of "where in the segment");
``steps_per_segment_bound_v*``: the exact optimum with one x per traversal under each speed rule
(:func:`pipeline.validate.offline.per_traversal_bound`).
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path

import pandas as pd

from pipeline.vehicle import EV_MIN_SPEED_MS
from pipeline.validate.offline import (LabTrip, best_window, car_decider, drive, drive_steps, lab_trips,
                                       per_traversal_bound, reference_decider, score, step_frame, step_trips)

HERE = Path(__file__).resolve().parent
DEFAULT_DB = HERE / "out" / "val_dublin_core_seed4_t160_validated.duckdb"

#: Policy variants the lab compares: name -> options of :func:`pipeline.plan.policy.build_policy`.
_BEFORE = {"weight": "ev_energy", "cost": "max", "reserve_share": 1.0, "margin_kwh": 0.010, "hour_kernel_h": None}
VARIANTS: dict[str, dict] = {
    # the policy as shipped before this lab: ē_max + the whole reserve, 10 Wh margin, d_s·ē_s, all-day branching
    "before": _BEFORE,
    # one lever at a time from "before"
    "before+mean_cost": {**_BEFORE, "cost": "mean"},
    "before+no_reserve_in_cost": {**_BEFORE, "reserve_share": 0.0},
    "before+no_margin": {**_BEFORE, "margin_kwh": 0.0},
    "before+nox_weight": {**_BEFORE, "weight": "exhaust"},
    "before+hour_branching": {**_BEFORE, "hour_kernel_h": 2.0},
    # the levers added one after the other
    "mean_cost+no_reserve": {**_BEFORE, "cost": "mean", "reserve_share": 0.0},
    "…+no_margin": {**_BEFORE, "cost": "mean", "reserve_share": 0.0, "margin_kwh": 0.0},
    "…+nox_weight": {**_BEFORE, "cost": "mean", "reserve_share": 0.0, "margin_kwh": 0.0, "weight": "exhaust"},
    # = the defaults: …+hour branching (kernel 2 h, prior 4 trips), thresholds >= r_n
    "default": {},
    # around the defaults
    "default_floor0": {"floor_share": 0.0},
    "default_floor0.5": {"floor_share": 0.5},
    "default_cost_x0.8": {"cost_scale": 0.8},
    "default_cost_x1.25": {"cost_scale": 1.25},
    # a cost between ē_mean and ē_max: + k spreads of one traversal's EV energy
    "default_cost_sd0.5": {"cost_sd": 0.5},
    "default_cost_sd1": {"cost_sd": 1.0},
    "default_cost_sd2": {"cost_sd": 2.0},
    "default_all_day": {"hour_kernel_h": None},
    "default_hours_k1_p2": {"hour_kernel_h": 1.0, "hour_prior": 2.0},
    "default_hours_k3_p8": {"hour_kernel_h": 3.0, "hour_prior": 8.0},
    # branch counts pooled over the nodes with the same last k segments
    "default_own_counts": {"context_k": None},
    "default_pool1": {"context_k": 1},
    "default_pool2": {"context_k": 2},
    "default_pool4": {"context_k": 4},
    "default_pool8": {"context_k": 8},
    "default_pool16": {"context_k": 16},
    "default_pool8_all_day": {"context_k": 8, "hour_kernel_h": None},
    # the floor without the wait part of the reserve (the car drives petrol while standing)
    "default_floor_moving": {"floor_wait": False},
    "default_floor_moving_pool8": {"floor_wait": False, "context_k": 8},
}

#: Row of the hindsight optimum with one electric share per traversal, in the lab's linear
#: composition (the ``hindsight`` row is the validate run's bound on 10 pieces per traversal).
PER_SEGMENT_BOUND = "hindsight_per_segment"
SHIPPED = "shipped"
#: Row of the default policy whose trie is the trip's own driven route (``KERB_LAB_ROUTE_KNOWN=1``).
ROUTE_KNOWN = "route_known"
#: Row of the default policy (all-day branching) whose trie holds every trip of the history,
#: the held-out ones too (``KERB_LAB_ROUTE_KNOWN=1``): the route distribution known in-sample.
DISTRIBUTION_KNOWN = "distribution_known"
def run_lab(db: str | Path, variants: dict[str, dict], refs: list[str], budget_kwh: float = 0.22,
            trips: int | None = None, route_known: bool = False) -> dict:
    """Every variant and reference strategy on the held-out trips of ``db``'s last validate run
    (``trips``: held out for the training split; default that run's ``--trips``; ``route_known``:
    also the default policy planned on each trip's own driven route, row :data:`ROUTE_KNOWN`)."""
    from pipeline.db import connect
    from pipeline.validate import data as vdata
    from pipeline.validate import hindsight as hs
    from pipeline.validate.stage import SAFETY_NET
    from pipeline.validate.strategies import ship

    con = connect(str(db), read_only=True)
    v = vdata.pick_vehicle(con, None)
    if trips is None:
        row = con.execute("SELECT params FROM runs WHERE stage = 'validate' AND status = 'ok' "
                          "ORDER BY run_id DESC LIMIT 1").fetchone()
        if row is None:
            raise SystemExit(f"policy_lab: {db} has no finished validate run")
        trips = int(json.loads(row[0])["trips"])
    train, held = vdata.split_trips(con, v, trips)
    k = vdata.plan_data(con, v, train)
    lt = lab_trips(con, v)
    stored = con.execute("SELECT trip_id, strategy, energy_used_kwh, exposure_nox_density, overrun_kwh FROM validation "
                         "WHERE vehicle_id = ? AND trip_id NOT LIKE 'route:%'", [v]).df()
    stored = stored[stored["trip_id"].isin({t.trip_id for t in lt})]
    bound = stored[stored["strategy"] == hs.BOUND]
    rows, facts = [], {}
    with tempfile.TemporaryDirectory(prefix="kerb_lab_") as tmp:
        for name in refs:  # guarded as kerb validate guards them (its safety net: Robust and shipped)
            guard = name in SAFETY_NET
            rows += [{"trip_id": t.trip_id, "strategy": name, **drive(t, reference_decider(name, k, t), budget_kwh, guard)}
                     for t in lt]
        for name, opts in variants.items():
            t0 = time.perf_counter()
            car, fx = ship(con, k, tmp, **opts)
            dt = time.perf_counter() - t0
            facts[name] = {"plan_export_s": round(dt, 2), "nodes": fx["nodes"], "bytes": fx["bytes"],
                           "fallback_segments": fx["fallback_segments"]}
            rows += [{"trip_id": t.trip_id, "strategy": name, **drive(t, car_decider(car), budget_kwh)} for t in lt]
        if route_known:  # the route lever's ceiling: the default policy told the trip's own driven route
            import copy

            for t in lt:
                seq = tuple(s for i, s in enumerate(t.trav["segment_id"]) if i == 0 or t.trav["segment_id"].iloc[i - 1] != s)
                kt = copy.copy(k)
                kt.trip_routes, kt.trip_hours = [("own", seq, 1.0)], {}
                car, _ = ship(con, kt, tmp)
                rows.append({"trip_id": t.trip_id, "strategy": ROUTE_KNOWN, **drive(t, car_decider(car), budget_kwh)})
            # the forecast's ceiling: the default policy whose trie holds every trip of the history
            # (held-out ones too, all day): the route distribution as well as this history can know it
            from pipeline.plan.knowledge import trip_route_hours, trip_routes

            kd = copy.copy(k)
            every = [*train, *held]
            kd.trip_routes, kd.trip_hours = trip_routes(every), trip_route_hours(every)
            car, _ = ship(con, kd, tmp, hour_kernel_h=None)
            rows += [{"trip_id": t.trip_id, "strategy": DISTRIBUTION_KNOWN, **drive(t, car_decider(car), budget_kwh)}
                     for t in lt]
    for t in lt:  # the lab's own ceiling: the exact optimum with one x per traversal, composed linearly
        b = hs.solve(t.trip_id, t.trav, budget_kwh)
        rows.append({"trip_id": t.trip_id, "strategy": PER_SEGMENT_BOUND, "energy_used_kwh": b.energy_kwh,
                     "exposure_nox_density": b.exposure, "overrun_kwh": max(0.0, b.energy_kwh - budget_kwh),
                     "guard_cut": False})
    lab = pd.concat([pd.DataFrame(rows), bound.assign(guard_cut=False)], ignore_index=True)
    check = stored[stored["strategy"].isin([*refs, SHIPPED, hs.BOUND])]
    return {"db": str(db), "vehicle": v, "trips": len(lt), "lab": score(lab, budget_kwh),
            "replayed": score(check, budget_kwh), "facts": facts, "rows": lab, "stored": stored}


def capture_steps(db: str | Path, out: Path) -> pd.DataFrame:
    """Replay the held-out trips of ``db``'s last validate run all electric and all petrol (the
    same scenes as that run: seed, walkers) and keep their steps (:func:`step_frame`) in ``out``."""
    from pipeline.db import connect
    from pipeline.network import sumo_net_path
    from pipeline.validate import data as vdata
    from pipeline.validate import hindsight as hs
    from pipeline.validate.replay import replay_runs
    from pipeline.validate.pieces import FractionIndex

    con = connect(str(db), read_only=True)
    p = json.loads(con.execute("SELECT params FROM runs WHERE stage = 'validate' AND status = 'ok' "
                               "ORDER BY run_id DESC LIMIT 1").fetchone()[0])
    v = vdata.pick_vehicle(con, p.get("vehicle"))
    train, held = vdata.split_trips(con, v, int(p["trips"]))
    todo, _ = vdata.held_out_trips(con, held)
    pdata = vdata.plan_data(con, v, train)
    ew = vdata.edge_weights(con, pdata.density)

    def density_of(s: str, h: int) -> float:
        return float(pdata.density[s][h]) if s in pdata.density else 0.0

    with tempfile.TemporaryDirectory(prefix="kerb_lab_steps_") as tmp:
        runs, _, _ = replay_runs(sumo_net_path(con), todo, [hs.EV_RUN, hs.PETROL_RUN], FractionIndex.from_db(con),
                                 lambda name, *_: 1.0 if name == hs.EV_RUN else 0.0, budget_kwh=float(p["budget_kwh"]),
                                 seed=int(p.get("seed", 0)), work_dir=Path(tmp), density_of=density_of,
                                 walker_weight=lambda e, h: float(ew[e][h]) if e in ew else 0.0,
                                 walker_scale=float(p.get("walker_scale", 1.0)), walker_cap=int(p.get("walker_cap", 150)))
    frame = step_frame(runs, density_of)
    out.parent.mkdir(parents=True, exist_ok=True)
    frame.to_parquet(out)
    return frame


def step_lab(db: str | Path, steps: Path, speeds: list[float], refs: list[str], budget_kwh: float = 0.22,
             variants: dict[str, dict] | None = None) -> pd.DataFrame:
    """The step-level rows (see the module docstring) scored as :func:`run_lab`'s: each policy
    variant (default: the defaults) with each minimum electric speed."""
    from pipeline.db import connect
    from pipeline.validate import data as vdata
    from pipeline.validate.stage import SAFETY_NET
    from pipeline.validate.strategies import ship

    frame = pd.read_parquet(steps) if steps.exists() else capture_steps(db, steps)
    st = step_trips(frame)
    con = connect(str(db), read_only=True)
    v = vdata.pick_vehicle(con, None)
    p = json.loads(con.execute("SELECT params FROM runs WHERE stage = 'validate' AND status = 'ok' "
                               "ORDER BY run_id DESC LIMIT 1").fetchone()[0])
    train, _ = vdata.split_trips(con, v, int(p["trips"]))
    k = vdata.plan_data(con, v, train)
    rows = []
    for name in refs:
        rows += [{"trip_id": t.trip_id, "strategy": f"steps_{name}",
                  **drive_steps(t, reference_decider(name, k), budget_kwh, guard=name in SAFETY_NET)} for t in st]
    with tempfile.TemporaryDirectory(prefix="kerb_lab_") as tmp:
        for name, opts in (variants or {"default": {}}).items():
            car, _ = ship(con, k, tmp, **opts)
            tag = "" if name == "default" else f"{name}_"
            for vmin in speeds:
                rows += [{"trip_id": t.trip_id, "strategy": f"steps_{tag}v{vmin:g}",
                          **drive_steps(t, car_decider(car), budget_kwh, vmin)} for t in st]
            if name == "default":  # where in the segment: a partial segment's stretch placed in hindsight
                rows += [{"trip_id": t.trip_id, "strategy": f"steps_best_window_v{vmin:g}",
                          **drive_steps(t, car_decider(car), budget_kwh, vmin, window=best_window)}
                         for vmin in (0.0, EV_MIN_SPEED_MS) for t in st]
    for vmin in sorted({0.0, *speeds}):  # the ceiling of a per-segment policy under each speed rule
        rows += [{"trip_id": t.trip_id, "strategy": f"steps_per_segment_bound_v{vmin:g}",
                  **per_traversal_bound(t, budget_kwh, vmin)} for t in st]
    rows = pd.DataFrame(rows)
    bound = con.execute("SELECT trip_id, strategy, energy_used_kwh, exposure_nox_density, overrun_kwh FROM validation "
                        "WHERE vehicle_id = ? AND strategy = 'hindsight'", [v]).df()
    rows = pd.concat([rows.replace({"strategy": {"steps_none_opt": "none_opt"}}),
                      bound[bound["trip_id"].isin(set(rows["trip_id"]))].assign(guard_cut=False)], ignore_index=True)
    return score(rows, budget_kwh)


def agreement(lab_rows: pd.DataFrame, stored: pd.DataFrame, names: list[str]) -> pd.DataFrame:
    """Per strategy: how the lab's per-trip exposure and energy follow the replay's (the lab's
    ``default`` variant against the replay's ``shipped``: the same file when the database's
    validate run was made with the current defaults)."""
    out = []
    for n in names:
        a = lab_rows[lab_rows["strategy"] == n].set_index("trip_id")
        b = stored[stored["strategy"] == (SHIPPED if n == "default" else n)].set_index("trip_id").reindex(a.index)
        ok = b["exposure_nox_density"].notna()
        if not ok.any():
            continue
        ea, eb = a.loc[ok, "exposure_nox_density"], b.loc[ok, "exposure_nox_density"]
        out.append({"strategy": n, "trips": int(ok.sum()),
                    "exposure_spearman": round(float(ea.rank().corr(eb.rank())), 3),
                    "exposure_lab_over_replay": round(float(ea.sum() / max(eb.sum(), 1e-9)), 3),
                    "energy_lab_over_replay": round(float(a.loc[ok, "energy_used_kwh"].sum()
                                                          / max(b.loc[ok, "energy_used_kwh"].sum(), 1e-9)), 3)})
    return pd.DataFrame(out)


def main() -> None:
    db = os.environ.get("KERB_LAB_DB", str(DEFAULT_DB))
    if not Path(db).exists():
        print(f"policy_lab: {db} not found (a validated database: `python -m bench validate` builds one)")
        return
    names = [n for n in os.environ.get("KERB_LAB_VARIANTS", ",".join(VARIANTS)).split(",") if n]
    bad = [n for n in names if n not in VARIANTS]
    if bad:
        raise SystemExit(f"policy_lab: unknown variant {bad[0]!r} (known: {', '.join(VARIANTS)})")
    refs = [n for n in os.environ.get("KERB_LAB_REFS", "none_opt,depleting,robust").split(",") if n]
    if "none_opt" not in refs:
        refs.insert(0, "none_opt")
    t0 = time.perf_counter()
    res = run_lab(db, {n: VARIANTS[n] for n in names}, refs, route_known=os.environ.get("KERB_LAB_ROUTE_KNOWN") == "1")
    pd.set_option("display.width", 200)
    print(f"{res['db']}: vehicle {res['vehicle']}, {res['trips']} held-out trips, {time.perf_counter() - t0:.1f} s")
    print("lab (composed from the all-EV / all-petrol replays, car's guard):")
    print(res["lab"].to_string(index=False))
    print("replayed by the validate run stored in the database (same trips):")
    print(res["replayed"].to_string(index=False))
    print("lab vs replay, per trip:")
    print(agreement(res["rows"], res["stored"], [*refs, *(["default"] if "default" in names else [])]).to_string(index=False))
    print("exports:", json.dumps(res["facts"]))
    steps = os.environ.get("KERB_LAB_STEPS")
    if steps:
        speeds = [float(x) for x in os.environ.get("KERB_LAB_MIN_SPEEDS", "0,0.5,1,2,3,5").split(",") if x]
        t1 = time.perf_counter()
        sv = [n for n in os.environ.get("KERB_LAB_STEP_VARIANTS", "default").split(",") if n]
        tab = step_lab(db, Path(steps), speeds, refs, variants={n: VARIANTS[n] for n in sv})
        print(f"step level ({steps}, {time.perf_counter() - t1:.1f} s): the replay's execution of each x, "
              "petrol below the minimum electric speed:")
        print(tab.to_string(index=False))
        res["steps"] = tab
    out = HERE / "out" / f"bench_policy_lab_{Path(db).stem}.json"
    out.write_text(json.dumps({"db": res["db"], "trips": res["trips"], "lab": res["lab"].to_dict("records"),
                               "replayed": res["replayed"].to_dict("records"), "facts": res["facts"],
                               "steps": res["steps"].to_dict("records") if "steps" in res else None}, indent=1))


if __name__ == "__main__":
    main()
