"""Validation benchmark: cost of online re-planning and replay speed.

Figures (also in ``bench/out/bench_validate.json``):

* µs per segment-entry decision of every strategy on a synthetic route store (100 routes of
  40-120 segments from one home, Zipf counts): the knapsack strategies against Robust (a HiGHS
  LP per decision) — the peer is the same Problem 1 solved with HiGHS (``KnapsackLP``);
* replay speed of a finished validation (simulated s per wall s of driving, per strategy) from
  the ``validation`` table of ``KERB_BENCH_VALIDATE_DB`` (default ``data/kerb.duckdb``) when it
  has rows; and, on that database's network, one route driven twice in the same libsumo
  simulation: with the simulator's whole-segment switching and no planning (peer) and with the
  fractional index and Average-Forecast re-planning at every entry (ours);
* with ``KERB_BENCH_VALIDATE_RUN=1``: the whole validation as ONE ``kerb validate`` call on a
  copy of that database (all strategies, ``KERB_BENCH_VALIDATE_TRIPS`` held-out trips, default
  50, budget 0.22 kWh, ``--report bench/out/validate_report``): wall time of the call, replay
  speed with and without start-up (SUMO start, walker routing), overruns per strategy (only
  Robust has a budget guard under it, its safety net: how often it acted, EV metres it cut),
  exposure reductions and the four qualitative checks.

The Dublin set-up is built from the repository (:mod:`bench.validate_setup`): when
``KERB_BENCH_VALIDATE_DB`` is not given, ``python -m bench validate`` builds (or finds, cached
under ``bench/out/val_dublin_core_seed<S>_t<N>.duckdb``) the seeded history — simulated driver
``car4`` on ``../shared/data/dublin/dublin.osm.pbf``, living within 500 m of the footfall
counters' centroid and driving to destinations within 2 km of it (where the pedestrians are
measured), GPS/CAN/real footfall density with the counter locations ingested, matched and
mined — prints how many held-out trips pass pedestrians, and runs the whole validation on it.
``KERB_BENCH_VALIDATE_HISTORY=second`` picks the second, independently seeded history (seed 11,
40 trips over 15 days, 5 held out) instead of the headline one (seed 4, 160 trips over 60 days,
50 held out); ``KERB_BENCH_VALIDATE_SEED`` / ``KERB_BENCH_VALIDATE_HISTORY_TRIPS`` /
``KERB_BENCH_VALIDATE_TRIPS`` / ``KERB_BENCH_VALIDATE_DAYS`` override seed, simulated trips,
held-out trips and days (a cached history built with other days is refused). The validated
copy is kept as ``..._validated.duckdb`` beside it (the report and the breakdown read it).
``python -m bench.bench_validate replace-bound SRC DST`` copies the hindsight rows of one validate
run over another's on the same history (e.g. the bound recomputed with newer code, ``kerb validate
--strategies none_opt,depleting,hindsight``), for ``kerb validate --rerender``.
"""

from __future__ import annotations

import json
import os
import random
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


def _store(rng: random.Random, n_routes: int = 100):
    segs = [f"s{k}" for k in range(3000)]
    routes = []
    for r in range(n_routes):
        n = rng.randint(40, 120)
        body = rng.sample(segs[1:], n - 1)
        routes.append((f"R{r}", tuple(["home"] + body), float(max(1, int(200 / (r + 1))))))
    return routes


def decision_speed() -> dict:
    from pipeline.plan.problems import KnapsackLP
    from pipeline.validate.strategies import STRATEGIES, Context, PlanData, decide_fraction, forecast

    rng = random.Random(0)
    routes = _store(rng)
    allsegs = {s for _, ss, _ in routes for s in ss}
    e = {s: rng.uniform(0.005, 0.05) for s in allsegs}
    data = PlanData(routes=routes, e_mean=e, e_max={s: 1.4 * v for s, v in e.items()},
                    density={s: np.full(24, rng.lognormvariate(4, 1)) for s in allsegs})
    out = {}
    r0 = routes[0][1]
    for name in STRATEGIES:
        if name == "shipped":  # the car's file, not a planner here (its decision time: the vehicle bench)
            continue
        n, t0 = 0, time.perf_counter()
        for k in range(0, 40, 2):  # entries along the most frequent route
            decide_fraction(name, data, Context(r0[k], list(r0[: k + 1]), 0.22, 12, list(r0[k:])))
            n += 1
        out[name] = round(1e6 * (time.perf_counter() - t0) / n, 1)
    fc = forecast(routes, "home", None)
    cost, ratio = fc.p * data.energy(fc.segs), data.d(fc.segs, 12)
    KnapsackLP(cost, ratio).solve(0.22)  # first HiGHS construction pays for the import
    t0 = time.perf_counter()
    for _ in range(20):
        KnapsackLP(cost, ratio).solve(0.22)
    out["peer_highs_p1_build_and_solve"] = round(1e6 * (time.perf_counter() - t0) / 20, 1)
    return out


def replay_speed(db: Path) -> dict | None:
    from pipeline.db import connect

    if not db.exists():
        return None
    try:
        con = connect(db, read_only=True)
        df = con.execute("SELECT strategy, sum(duration_s) sim, sum(wall_s) wall, count(*) n FROM validation "
                         "GROUP BY 1 ORDER BY 1").df()
        con.close()
    except Exception as e:  # locked or foreign database
        print(f"({db}: {str(e).splitlines()[0]})")
        return None
    if df.empty:
        return None
    return {r.strategy: {"runs": int(r.n), "sim_s_per_wall_s": round(r.sim / r.wall, 1)} for r in df.itertuples()}


def peer_drive(db: Path) -> dict | None:
    """One stored route driven with the simulator's plain switching and with ours."""
    from pipeline.db import connect
    from pipeline.network import sumo_net_path, sumo_route_for_segments
    from pipeline.simulate.drive import Battery, drive_trip
    from pipeline.simulate.segmap import SegmentIndex
    from pipeline.constructs.driver import PlannedTrip
    from pipeline.sumo import Simulation, SumoOptions, add_phev_type
    from pipeline.validate import data as vdata
    from pipeline.validate.pieces import FractionIndex
    from pipeline.validate.strategies import Context, decide_fraction

    if not db.exists():
        return None
    try:
        con = connect(db, read_only=True)
        v = vdata.pick_vehicle(con, None)
        train, _ = vdata.split_trips(con, v, 1)
        pdata = vdata.plan_data(con, v, train)
        rid, segs, _ = max(pdata.routes, key=lambda r: r[2])
        edges = sumo_route_for_segments(con, segs)
        net, plain, frac = sumo_net_path(con), SegmentIndex.from_db(con), FractionIndex.from_db(con)
        con.close()
    except Exception as e:  # no validated vehicle there
        print(f"({db}: {str(e).splitlines()[0]})")
        return None
    out = {}
    with Simulation(net, SumoOptions(seed=0)) as sim:
        vt = add_phev_type()
        for label, index in (("peer_plain_switching", plain), ("ours_fraction_replanning", frac)):
            bat = Battery(soc=0.5, reserve=-1.0)
            prefix: list[str] = []

            def zone(piece, index=index, bat=bat, prefix=prefix):
                if index is plain:
                    return True
                if piece.endswith("#petrol"):
                    return False
                prefix.append(piece)
                x = decide_fraction("average", pdata, Context(piece, list(prefix), 0.22 - (0.5 - bat.soc) * 4.4, 12))
                index.fraction[piece] = x
                return x > 0

            trip = PlannedTrip(f"bench_{label}", 0, tuple(edges), sim.time, False, False)
            w0, s0 = time.perf_counter(), sim.time
            drive_trip(sim, trip, sim.time, index, bat, zone, vt)
            out[label] = round((sim.time - s0) / (time.perf_counter() - w0), 1)
    out["ratio_ours_vs_peer"] = round(out["ours_fraction_replanning"] / out["peer_plain_switching"], 2)
    return out


def full_run(db: Path, trips: int = 50, copy: Path | None = None, report: Path | None = None) -> dict | None:
    """One ``kerb validate`` call over the held-out trips on a copy of ``db`` (see the docstring);
    the copy is ``copy`` when given (kept), else a temporary file."""
    import shutil
    import subprocess
    import sys
    import tempfile

    if not db.exists():
        return None
    report = report or HERE / "out" / "validate_report"
    with tempfile.TemporaryDirectory(prefix="kerb_bench_validate_") as tmp:
        copy = copy or Path(tmp) / "kerb.duckdb"
        shutil.copyfile(db, copy)
        cmd = [sys.executable, "-m", "cli.main", "--db", str(copy), "--json", "validate", "--trips", str(trips),
               "--budget-kwh", "0.22", "--report", str(report)]
        t0 = time.perf_counter()
        cp = subprocess.run(cmd, capture_output=True, text=True, cwd=HERE.parent)
        wall = time.perf_counter() - t0
        same = same_trajectories(copy) if cp.returncode == 0 else None
    if cp.returncode != 0:
        print(f"(kerb validate failed: {cp.stderr.strip().splitlines()[-1:]})")
        return None
    (report / "validate.json").write_text(cp.stdout)
    return {**summarise_run(json.loads(cp.stdout), wall), "same_trajectories": same}


def same_trajectories(db: Path) -> dict:
    """How fair the replay was: held-out trips on which every replayed strategy entered every
    segment at the same time as the all-electric run (the replay drives all runs of a trip on
    one trajectory, :mod:`pipeline.validate.replay`), out of the trips with that run."""
    import duckdb

    con = duckdb.connect(str(db), read_only=True)
    try:
        seg = con.execute("SELECT trip_id, strategy, list(segment_id ORDER BY seq) s, list(t_enter ORDER BY seq) t "
                          "FROM validation_segments WHERE trip_id NOT LIKE 'route:%' AND strategy <> 'hindsight' "
                          "GROUP BY 1, 2").df()
    finally:
        con.close()
    ref = {r.trip_id: (list(r.s), list(r.t)) for r in seg.itertuples() if r.strategy == "all_ev"}
    differ = sorted({r.trip_id for r in seg.itertuples() if r.trip_id in ref and (list(r.s), list(r.t)) != ref[r.trip_id]})
    return {"trips": len(ref), "identical": len(ref) - len(differ), "differing": differ}


def history() -> tuple[Path, int, bool]:
    """The database to validate, the held-out trips, and whether it is a built history
    (``KERB_BENCH_VALIDATE_DB`` not given)."""
    from bench import validate_setup as vs

    trips_env = os.environ.get("KERB_BENCH_VALIDATE_TRIPS")
    if os.environ.get("KERB_BENCH_VALIDATE_DB"):
        return Path(os.environ["KERB_BENCH_VALIDATE_DB"]), int(trips_env or 50), False
    seed, n, days, held = vs.SECOND if os.environ.get("KERB_BENCH_VALIDATE_HISTORY") == "second" else vs.HEADLINE
    seed = int(os.environ.get("KERB_BENCH_VALIDATE_SEED", seed))
    n = int(os.environ.get("KERB_BENCH_VALIDATE_HISTORY_TRIPS", n))
    days = int(os.environ.get("KERB_BENCH_VALIDATE_DAYS", days))
    db, facts = vs.build_history(seed, n, days)
    how = "cached" if facts.get("cached") else f"built in {facts['build_wall_s']} s"
    print(f"validation history: {db} ({how})")
    held = int(trips_env or held)
    print("held-out trips passing pedestrians:", vs.pedestrian_share(db, held))
    return db, held, True


def summarise_run(r: dict, wall: float) -> dict:
    """The figures of a ``kerb validate --json`` result."""
    rp = r["replay"]
    overhead = rp.get("sumo_start_s", 0.0)
    return {
        "call_wall_s": round(wall, 1), "held_out_trips": r["held_out_trips"], "runs": r["runs"],
        "runs_failed": r["runs_failed"], "simulated_s": rp["simulated_s"],
        "sim_s_per_wall_s_driving": rp["sim_s_per_wall_s"],
        "sim_s_per_wall_s_stage": round(rp["simulated_s"] / rp["stage_wall_s"], 1),
        "sim_s_per_wall_s_call": round(rp["simulated_s"] / wall, 1),
        "sumo_start_s": overhead, "walker_routing_s": rp.get("walker_routing_s"),
        "stage_wall_s": rp["stage_wall_s"], "overruns": r["overruns"], "guard": r["guard"],
        "robust_net": r.get("robust_net"), "guard_cuts": r.get("guard_cuts"), "guard_cut_ev_m": r.get("guard_cut_ev_m"),
        "robust_allowance": r.get("robust_allowance"),
        "reduction_vs_none_opt": {x["strategy"]: [x["median"], x["q25"], x["q75"]] for x in r["reduction_vs_none_opt"]},
        "reduction_vs_depleting": {x["strategy"]: [x["median"], x["q25"], x["q75"]] for x in r["reduction_vs_depleting"]},
        "checks": {k: v.get("holds") for k, v in r["checks"].items()}, "report": r.get("report"),
        "side_by_side": side_by_side(r), "exceptions": exceptions(r), "breakdown": r.get("breakdown"),
        "shipped_export": {k: v for k, v in (r.get("shipped_export") or {}).items() if k != "path"},
    }


def side_by_side(r: dict) -> list[dict]:
    """Per strategy: overruns > 1 Wh, budget used, reductions and share of hindsight captured."""
    def triple(key, s):
        x = next((x for x in r.get(key, []) if x["strategy"] == s), None)
        return None if x is None else [x["median"], x["q25"], x["q75"]]

    out = []
    for s, u in r.get("budget_used", {}).items():
        out.append({"strategy": s, "over_1wh": u["over_1wh"], "max_overrun_wh": round(u["max_overrun_wh"], 2),
                    "budget_used_median": u["median"], "vs_none_opt": triple("reduction_vs_none_opt", s),
                    "vs_depleting": triple("reduction_vs_depleting", s),
                    "share_vs_none_opt": triple("hindsight_share_vs_none_opt", s),
                    "share_vs_depleting": triple("hindsight_share_vs_depleting", s)})
    return out


def exceptions(r: dict, name: str = "shipped") -> list[dict]:
    """Trips where ``name`` is worse than None-Opt or charge-depleting, each with its split."""
    per = r.get("breakdown_trips") or []
    by = {(x["trip_id"], x["strategy"]): x for x in per}
    out = []
    for (tid, s), x in by.items():
        if s != name:
            continue
        worse = [ref for ref in ("none_opt", "depleting") if (tid, ref) in by and x["E_S"] > by[(tid, ref)]["E_S"]]
        if worse:
            out.append({"trip_id": tid, "worse_than": worse, "share": x["share"],
                        **{k: x[k] for k in ("energy_realisation", "what_is_avoided", "route_forecast", "execution",
                                             "density_model")}})
    return out


def print_side_by_side(rows: list[dict]) -> None:
    def pct(t):
        return "-" if not t or t[0] is None else f"{100 * t[0]:6.1f}% [{100 * t[1]:.0f},{100 * t[2]:.0f}]"

    print(f"{'strategy':<17}{'>1Wh':>5}{'max Wh':>8}{'used':>7}{'vs None-Opt':>20}{'vs depleting':>20}"
          f"{'share (None-Opt)':>20}{'share (depl.)':>20}")
    for x in rows:
        print(f"{x['strategy']:<17}{x['over_1wh']:>5}{x['max_overrun_wh']:>8.1f}{100 * x['budget_used_median']:>6.1f}%"
              f"{pct(x['vs_none_opt']):>20}{pct(x['vs_depleting']):>20}{pct(x['share_vs_none_opt']):>20}"
              f"{pct(x['share_vs_depleting']):>20}")


def main() -> None:
    db, held, built = history()
    res = {"history": str(db), "decision_us": decision_speed()}
    print("µs per segment-entry decision:", res["decision_us"])
    res["replay_from_table"] = replay_speed(db)
    print(f"replay speed from {db} (simulated s per wall s):", res["replay_from_table"])
    res["drive_peer"] = peer_drive(db)
    print("one route, simulated s per wall s:", res["drive_peer"])
    (HERE / "out").mkdir(exist_ok=True)
    if built or os.environ.get("KERB_BENCH_VALIDATE_RUN") == "1":
        keep = db.with_name(db.stem + "_validated.duckdb") if built else None
        res["full_run"] = full_run(db, held, keep, HERE / "out" / f"validate_report_{db.stem}" if built else None)
        print("one kerb validate call:", json.dumps(res["full_run"], indent=1))
        if res["full_run"]:
            print_side_by_side(res["full_run"]["side_by_side"])
            print("trips on which every strategy drove the all-electric run's trajectory:",
                  res["full_run"]["same_trajectories"])
    name = f"bench_validate_{db.stem}.json" if built else "bench_validate.json"
    (HERE / "out" / name).write_text(json.dumps(res, indent=2))


def replace_bound(source: Path, target: Path) -> int:
    """Copy the hindsight rows (the bound, its replay and the two extreme runs) of the validate
    run in ``source`` over those of ``target`` (same history, same held-out trips and seed: the
    walkers of a trip are drawn per trip, whatever the strategies); returns the rows copied.
    Then ``kerb --db target validate --rerender --report DIR`` recomputes every figure."""
    import duckdb

    from pipeline.validate import hindsight as hs

    names = (hs.BOUND, *hs.RUNS)
    con = duckdb.connect(str(target))
    try:
        con.execute(f"ATTACH '{source}' AS src (READ_ONLY)")
        n = 0
        tables = {r[0] for r in con.execute("SELECT table_name FROM duckdb_tables() WHERE database_name = 'src'").fetchall()}
        for t in ("validation", "validation_segments", "validation_pieces"):
            if t == "validation_pieces" and t not in tables:  # a run older than the pieces
                continue
            con.execute(f"DELETE FROM {t} WHERE strategy IN {names}")
            n += con.execute(f"INSERT INTO {t} SELECT * FROM src.{t} WHERE strategy IN {names} "
                             "AND trip_id NOT LIKE 'route:%'").fetchone()[0]
        con.execute("DETACH src")
    finally:
        con.close()
    return n


if __name__ == "__main__":
    import sys

    if sys.argv[1:2] == ["replace-bound"]:  # python -m bench.bench_validate replace-bound SRC DST
        print(replace_bound(Path(sys.argv[2]), Path(sys.argv[3])), "rows copied")
    else:
        main()
