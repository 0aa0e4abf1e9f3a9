"""Planner benchmark: all origins × 24 hours for one vehicle, export size, in-car lookup speed.

Route store: 100 routes of 40-150 segments (random walks without repeats, from a handful of
home/work places) with Zipf-like counts. Segment ids come from a real network database when
one is given (``KERB_BENCH_NETWORK_DB``, e.g. a built Dublin DB; else ``data/kerb.duckdb`` if
it has segments), otherwise synthetic ids on a synthetic grid. Energies ~ 0.15 kWh/km with
noise, hourly pedestrian profiles (10 % of segment-hours missing), flows.

Figures (also in ``bench/out/bench_plan.json``). On a real network the store's segments get
the network's geometry and successors, so the adaptive policy's export is the whole signed file
a real vehicle loads (policy + the car's geometry section), measured against the 256 kB goal.

* ``kerb plan`` stage wall time (read tables, compute, write ``schedules``) for Problems 1/3
  (closed form) — goal <= 10 s on 2 cores — and the compute part alone;
* Problem 2 (one threshold LP per origin x hour) against tracing its breakpoints by
  parametric HiGHS solves (sampled, extrapolated);
* export file size per vehicle;
* ``VehicleSchedule.x`` µs per query in process (goal <= 5 µs) against the peer that has no
  table: re-solving Problem 1 in HiGHS on the car (model prebuilt, only the budget changed);
* the adaptive policy (the default export, :mod:`pipeline.plan.policy`): planning wall time for
  every trie node and Markov-fallback segment x 24 h (goal <= 10 s on 2 cores), export size
  (goal <= 256 kB), and the car's decision time per segment entry replaying the stored routes and
  trips leaving them: the whole prefix walked each time (goal <= 1 ms pure Python) and the
  incremental :class:`pipeline.vehicle.Trip` (one table lookup per entry, goal <= 5 µs).

The network: ``KERB_BENCH_NETWORK_DB``, else ``data/kerb.duckdb``, else the Dublin network the
validation bench builds (``bench/out/val_dublin_network.duckdb``), else a synthetic grid. The
Markov model of the policy's fallback is counted from the store's routes (each driven ``count``
times).
"""

from __future__ import annotations

import json
import os
import random
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


def _network(rng: random.Random) -> tuple[dict[str, list[str]], dict[str, float], str, list]:
    """Successor lists and lengths from a real network DB if available, else a synthetic grid."""
    from pipeline.db import connect

    for cand in (os.environ.get("KERB_BENCH_NETWORK_DB"), "data/kerb.duckdb",
                 str(HERE / "out" / "val_dublin_network.duckdb")):
        if not cand or not Path(cand).exists():
            continue
        try:  # read-only: falls back to the writer's snapshot while another process holds the file
            con = connect(cand, read_only=True)
            segs = con.execute("SELECT segment_id, from_node, to_node, length_m FROM segments").fetchall()
            succ_rows = con.execute("SELECT segment_id, next_segment_id FROM segment_successors").fetchall()
            con.close()
        except Exception as e:  # a locked, foreign or half-built database: use the synthetic grid
            print(f"(network {cand} unusable: {str(e).splitlines()[0]})")
            continue
        if len(segs) > 1000:
            succ: dict[str, list[str]] = {}
            for a, b in succ_rows:
                succ.setdefault(a, []).append(b)
            return succ, {s: float(length) for s, _, _, length in segs}, cand, segs
    n = 60  # synthetic 60 x 60 grid, both directions
    succ, length, segs = {}, {}, []
    for i in range(n):
        for j in range(n):
            for di, dj in ((0, 1), (1, 0), (0, -1), (-1, 0)):
                a, b = (i, j), (i + di, j + dj)
                if 0 <= b[0] < n and 0 <= b[1] < n:
                    sid = f"g{a[0]}_{a[1]}-{b[0]}_{b[1]}"
                    length[sid] = rng.uniform(40, 100)
                    segs.append((sid, a[0] * n + a[1], b[0] * n + b[1], length[sid]))
    by_from: dict[tuple, list[str]] = {}
    for sid in length:
        a = sid[1:].split("-")[0]
        by_from.setdefault(a, []).append(sid)
    for sid in length:
        b = sid.split("-")[1]
        succ[sid] = by_from.get(b, [])
    return succ, length, "synthetic grid", segs


def make_store(seed: int = 0, n_routes: int = 100):
    rng = random.Random(seed)
    succ, length, source, segs = _network(rng)
    starts = rng.sample(sorted(s for s in succ if succ[s]), 6)
    routes = []
    while len(routes) < n_routes:
        want = rng.randint(40, 150)
        cur = rng.choice(starts)
        path, seen = [cur], {cur}
        while len(path) < want:
            nxt = [s for s in succ.get(cur, []) if s not in seen]
            if not nxt:
                break
            cur = rng.choice(nxt)
            path.append(cur)
            seen.add(cur)
        if len(path) >= 40:
            routes.append((f"R{len(routes):03d}", path, max(1, int(200 / (len(routes) + 1) ** 1.1))))
    return routes, length, source, segs


def fill_db(db: Path, routes, length, segs, vehicle="bench"):
    import pandas as pd

    from pipeline.db import connect

    rng = np.random.default_rng(1)
    con = connect(db)
    used = sorted({s for _, r, _ in routes for s in r})
    con.register("_s", pd.DataFrame(segs, columns=["segment_id", "from_node", "to_node", "length_m"]))
    con.execute("INSERT INTO segments (segment_id, from_node, to_node, length_m) SELECT * FROM _s")
    con.register("_r", pd.DataFrame({"vehicle_id": vehicle, "route_id": [r for r, _, _ in routes],
                                     "segments": [p for _, p, _ in routes], "count": [c for _, _, c in routes]}))
    con.execute("INSERT INTO routes (vehicle_id, route_id, segments, count) SELECT * FROM _r")
    mean = np.array([length[s] for s in used]) * 0.00015 * rng.uniform(0.6, 1.4, len(used))
    con.register("_e", pd.DataFrame({"vehicle_id": vehicle, "segment_id": used, "n": 10, "mean_kwh": mean,
                                     "max_kwh": mean * rng.uniform(1.1, 1.6, len(used)), "source": "model"}))
    con.execute("INSERT INTO segment_energy BY NAME SELECT * FROM _e")
    profile = 0.3 + np.sin(np.linspace(0, np.pi, 24)) ** 2
    base = rng.lognormal(3, 1, len(used))
    dens = np.outer(profile, base) * rng.uniform(0.8, 1.2, (24, len(used)))
    hh, ss = np.meshgrid(np.arange(24), np.arange(len(used)), indexing="ij")
    keep = rng.random((24, len(used))) > 0.1
    con.register("_d", pd.DataFrame({"segment_id": np.array(used, dtype=object)[ss[keep]], "hour": hh[keep],
                                     "persons": np.round(dens[keep], 1), "source": "bench"}))
    con.execute("INSERT INTO pedestrian_density BY NAME SELECT * FROM _d")
    con.register("_f", pd.DataFrame({"segment_id": np.array(used, dtype=object)[ss.ravel()], "hour": hh.ravel(),
                                     "flow": rng.uniform(0.2, 3, ss.size), "source": "bench"}))
    con.execute("INSERT INTO segment_flow BY NAME SELECT * FROM _f")
    return con, used


def paper_figures() -> dict:
    """The paper's case studies through the planner (Y network, worked example, 4-route sweep)
    and the exact path against HiGHS on 1,000 random instances."""
    from pipeline.constructs.route import Route
    from pipeline.constructs.schedule import Instance, SegmentData
    from pipeline.plan.examples import four_routes, worked_example, y_network
    from pipeline.plan.instance import parse_instance
    from pipeline.plan.problems import KnapsackLP, RobustLP
    from pipeline.plan.solve import prepare, solve_instance

    fig: dict = {}
    cases = {"P1": y_network("expected"), "P3": y_network("flow"),
             "P3 cap r3<=800": y_network("flow", pollutant_caps={"r3": 800}),
             "green r3, 0.04 kWh": y_network("flow", budget=0.04, green_zones=["r3"])}
    for name, doc in cases.items():
        sol = solve_instance(parse_instance(doc))
        u = sol.pollutant_units
        fig[f"Y {name}"] = {"status": sol.status, "units": {k: round(v, 9) for k, v in u.items()},
                            "message": sol.message}
        print(f"Y network {name:<20} {sol.status:<10} units r1/r2/r3 = "
              f"{u['r1']:.0f}/{u['r2']:.0f}/{u['r3']:.0f}  {sol.message if sol.status != 'optimal' else ''}")
    probs = solve_instance(parse_instance(worked_example())).probabilities
    fig["worked_example_p"] = probs
    print("worked example p(r1..r5) = " + ", ".join(f"{probs[f'r{k}']:.6f}" for k in range(1, 6))
          + "  (1, 3/7, 1/7, 6/7, 4/7)")
    routes, segs, mean, mx, dens = four_routes()
    pm = prepare("expected", "r1", 0.0, routes, {s: SegmentData(mean[s], dens[s]) for s in segs}, frozenset())
    px = prepare("expected", "r1", 0.0, routes, {s: SegmentData(mx[s], dens[s]) for s in segs}, frozenset())
    m_avg, m_max = KnapsackLP(pm.cost, pm.ratio), KnapsackLP(px.cost, px.ratio)
    m_rob = RobustLP(pm.e, pm.route_cols, pm.value)
    total = float(pm.cost.sum())
    gap_used = gap_max = over_p2 = 0.0
    n_below = 0
    diff, ratios = [], []
    for E in np.linspace(0.0, 0.22, 1000):
        _, x1, j_avg = m_avg.solve(E)
        _, x2, j_max = m_max.solve(E)
        _, x3, _ = m_rob.solve(E)
        if E < total:
            n_below += 1
            gap_used = max(gap_used, abs(float(pm.cost @ x1) - E))
        gap_max = max(gap_max, float(pm.value @ x2) - j_avg)
        if j_avg > 0:
            ratios.append(float(pm.value @ x2) / j_avg)
        diff.append(j_max - j_avg)
        over_p2 = max(over_p2, float((pm.route_energy(x3) - E).max()))
    fig["sweep"] = {"total_expected_kwh": total, "budgets_below_total": n_below,
                    "max_abs_used_minus_budget": gap_used, "max_Jmean(xmax)_minus_Jmean(xavg)": gap_max,
                    "max_route_energy_minus_budget_P2": over_p2,
                    "min_Vmax_minus_Vavg": float(min(diff)),
                    "mean_Javg(xmax)/Javg(xavg)": float(np.mean(ratios))}
    print(f"4-route sweep (1000 budgets 0-0.22 kWh, total expected {total:.4f} kWh): "
          f"|used - budget| <= {gap_used:.1e} on {n_below} budgets below the total; "
          f"J_avg(x_max) - J_avg(x_avg) <= {gap_max:.1e} (mean ratio {np.mean(ratios):.3f}); P2 max(route energy - budget) = {over_p2:.1e}; "
          f"V_max - V_avg >= {min(diff):.3g} (each scored with its own energies)")
    rng = np.random.default_rng(0)
    worst, mism = 0.0, 0
    for _ in range(1000):
        n = int(rng.integers(1, 12))
        ids = [f"s{k}" for k in range(n)]
        sd = {s: SegmentData(float(rng.integers(0, 50)) / 1000, float(rng.integers(0, 6) * 10),
                             float(rng.integers(1, 4))) for s in ids}
        rts = tuple(Route(f"R{k}", tuple(["s0"] + [s for s in rng.permutation(ids)[: rng.integers(0, n + 1)]
                                                  if s != "s0"]), int(rng.integers(1, 9)))
                    for k in range(int(rng.integers(1, 5))))
        inst = Instance(problem=str(rng.choice(["expected", "flow"])), segments=sd,
                        budget_kwh=float(rng.integers(0, 150)) / 1000, origin="s0", routes=rts,
                        green_zones=frozenset(rng.choice(ids, int(rng.integers(0, 3))).tolist()))
        a, b = solve_instance(inst, "exact"), solve_instance(inst, "highs")
        mism += a.status != b.status
        if a.status == b.status == "optimal":
            worst = max(worst, abs(a.objective - b.objective))
    fig["exact_vs_highs"] = {"instances": 1000, "status_mismatches": mism, "max_objective_gap": worst}
    print(f"exact knapsack vs HiGHS on 1000 random instances: {mism} status mismatches, max objective gap {worst:.1e}")
    return fig


def main() -> None:
    from pipeline.export.stage import export_vehicle
    from pipeline.plan.inputs import load_inputs
    from pipeline.plan.problems import KnapsackLP, RobustLP
    from pipeline.plan.schedule import compute_schedule, origin_arrays
    from pipeline.plan.stage import plan
    from pipeline.vehicle import VehicleSchedule

    out: dict = {"paper": paper_figures()}
    routes, length, source, segs = make_store()
    lens = [len(p) for _, p, _ in routes]
    with tempfile.TemporaryDirectory() as tmp:
        db = Path(tmp) / "bench.duckdb"
        con, used = fill_db(db, routes, length, segs)
        out["store"] = {"network": source, "routes": len(routes), "segments_min_max": [min(lens), max(lens)],
                        "distinct_segments": len(used)}
        print(f"route store: {len(routes)} routes, {min(lens)}-{max(lens)} segments, {len(used)} distinct "
              f"segments on {source}")
        for problem in ("expected", "flow"):
            t = time.perf_counter()
            res = plan(con, "bench", problem)
            wall = time.perf_counter() - t
            out[f"plan_{problem}_s"] = round(wall, 3)
            print(f"kerb plan --problem {problem}: {res['rows']} rows (origins x 24 h) in {wall:.2f} s "
                  f"(goal <= 10 s)")
        inp = load_inputs(con, "bench")
        t = time.perf_counter()
        compute_schedule(inp, "expected", progress=False)
        out["compute_expected_s"] = round(time.perf_counter() - t, 3)
        print(f"  of which the closed-form computation: {out['compute_expected_s']:.2f} s")
        # Problem 2: one threshold LP per origin x hour (closed form, see RobustThreshold) ...
        t = time.perf_counter()
        res = plan(con, "bench", "robust")
        out["plan_robust_s"] = round(time.perf_counter() - t, 3)
        print(f"kerb plan --problem robust: {res['rows']} rows in {out['plan_robust_s']:.2f} s")
        # ... against the peer: tracing the whole piecewise-linear x_i(E) by parametric HiGHS solves
        sample = random.Random(2).sample(sorted(inp.by_segment), 10)
        t = time.perf_counter()
        for o in sample:
            idx, p, rcols, col = origin_arrays(inp, o)
            e = inp.energy[idx]
            lp = RobustLP(e, rcols, p * inp.density[0, idx] * e)
            for h in range(24):
                lp.set_value(p * inp.density[h, idx] * e)
                lp.breakpoints(col)
        per = (time.perf_counter() - t) / (len(sample) * 24)
        out["robust_trace_ms_per_origin_hour"] = round(per * 1000, 2)
        print(f"  peer: parametric breakpoint trace {per * 1000:.1f} ms per origin x hour -> "
              f"~{per * len(inp.by_segment) * 24:.0f} s for all origins "
              f"({per * len(inp.by_segment) * 24 / out['plan_robust_s']:.0f}x slower)")
        path = Path(tmp) / "bench.kerb"
        ex = export_vehicle(con, "bench", path, "expected")
        out["export_bytes"] = ex["bytes"]
        out["export_bytes_per_origin_hour"] = round(ex["bytes"] / (ex["origins"] * 24), 2)
        print(f"export: {ex['bytes'] / 1024:.1f} KiB for {ex['origins']} origins x 24 h "
              f"({out['export_bytes_per_origin_hour']:.2f} B per origin-hour)")
        t = time.perf_counter()
        sched = VehicleSchedule.load(path)
        out["load_ms"] = round((time.perf_counter() - t) * 1000, 2)
        rng = random.Random(3)
        origins = sorted(inp.by_segment)
        qs = [(rng.choice(origins), rng.uniform(0, 0.5), rng.randrange(24)) for _ in range(200_000)]
        x = sched.x
        t = time.perf_counter()
        for s, E, h in qs:
            x(s, E, h)
        us = (time.perf_counter() - t) / len(qs) * 1e6
        out["lookup_us"] = round(us, 3)
        # peer: no table, re-solve Problem 1 with HiGHS on the car (model prebuilt per origin)
        o = origins[0]
        idx, p, rcols, col = origin_arrays(inp, o)
        m = KnapsackLP(p * inp.energy[idx], inp.density[9, idx])
        t = time.perf_counter()
        for E in np.linspace(0, 0.5, 300):
            m.solve(E)
        peer = (time.perf_counter() - t) / 300 * 1e6
        out["highs_resolve_us"] = round(peer, 1)
        print(f"vehicle lookup: {us:.2f} us per query in process (goal <= 5 us; file load {out['load_ms']:.0f} ms); "
              f"peer (HiGHS re-solve on the car, {len(idx)} columns): {peer:.0f} us -> {peer / us:.0f}x")
        out["policy"] = policy_figures(con, Path(tmp), routes, sorted(length), source)
        con.close()
    (HERE / "out").mkdir(exist_ok=True)
    (HERE / "out" / "bench_plan.json").write_text(json.dumps(out, indent=2))


def add_geometry(con, network_db: str) -> bool:
    """Copy the real network's segment geometry and successors into the bench database, so the
    export carries the car's geometry section as a real vehicle's does (False: synthetic grid)."""
    if not Path(network_db).exists():
        return False
    con.execute(f"ATTACH '{network_db}' AS net (READ_ONLY)")
    try:
        con.execute("UPDATE segments SET geometry = n.geometry FROM net.segments n "
                    "WHERE segments.segment_id = n.segment_id")
        con.execute("INSERT INTO segment_successors BY NAME SELECT s.* FROM net.segment_successors s "
                    "WHERE s.segment_id IN (SELECT segment_id FROM segments) "
                    "AND s.next_segment_id IN (SELECT segment_id FROM segments)")
    finally:
        con.execute("DETACH net")
    return True


def policy_figures(con, tmp: Path, routes, network: list[str], source: str = "") -> dict:
    """Plan, export and drive the adaptive policy of the bench vehicle (see the module docstring)."""
    from pipeline.export.stage import export_vehicle
    from pipeline.keys import init_keys
    from pipeline.mine.markov import MarkovModel, count_transitions, write_transitions
    from pipeline.plan.knowledge import from_tables
    from pipeline.plan.policy import build_policy
    from pipeline.vehicle import VehicleSchedule

    seqs = [p for _, p, c in routes for _ in range(int(c))]
    write_transitions(con, "bench", MarkovModel(count_transitions(seqs, 1), 1))
    t = time.perf_counter()
    know = from_tables(con, "bench")
    t_know = time.perf_counter() - t
    t = time.perf_counter()
    pol = build_policy(know)
    t_plan = time.perf_counter() - t
    t = time.perf_counter()
    build_policy(know, workers=2)
    t_plan2 = time.perf_counter() - t
    path = tmp / "bench.policy.kerb"
    with_geometry = add_geometry(con, source)  # the whole file the car loads: policy + geometry, signed
    keys = init_keys(tmp / "keys")
    t = time.perf_counter()
    ex = export_vehicle(con, "bench", path, key=keys["private_key"])
    t_export = time.perf_counter() - t
    sched = VehicleSchedule.load(path)
    fig = {"trie_nodes": len(pol.trie.seg), "fallback_segments": len(pol.fb_segments), "hours": 24,
           "knowledge_s": round(t_know, 3), "plan_s": round(t_plan, 3), "plan_2_workers_s": round(t_plan2, 3),
           "export_stage_s": round(t_export, 3),
           "export_bytes": ex["bytes"], "export_signed": ex["signed"], "geometry_segments": ex["geometry_segments"],
           "export_block_bytes": ex["block_bytes"], "payload_uncompressed_bytes": ex["payload_uncompressed_bytes"],
           "quantum_kwh": pol.quantum_kwh}
    print(f"adaptive policy: {len(pol.trie.seg)} trie nodes + {len(pol.fb_segments)} fallback segments x 24 h "
          f"planned in {t_plan:.2f} s, {t_plan2:.2f} s on 2 processes (goal <= 10 s on 2 cores; knowledge read "
          f"{t_know:.2f} s, whole export stage {t_export:.2f} s)")
    what = (f"policy + geometry of {ex['geometry_segments']} segments" if with_geometry
            else "policy only: synthetic grid, no geometry")
    print(f"  whole vehicle file ({what}, signed={ex['signed']}): {ex['bytes']} bytes = {ex['bytes'] / 1000:.1f} kB "
          f"for {len(routes)} routes, {ex['bytes'] / 256e3:.0%} of the 256 kB goal; thresholds quantised to "
          f"{pol.quantum_kwh * 1e3:.3g} Wh; uncompressed blocks "
          + ", ".join(f"{k} {v / 1000:.1f} kB" for k, v in ex["block_bytes"].items() if v))
    rng = random.Random(4)
    trips = []
    stored = {s for _, segs, _ in routes for s in segs}
    elsewhere = [s for s in network if s not in stored]
    for _, segs, _ in routes:  # on the stored routes, and each leaving them at a random point too
        segs = list(segs)
        trips.append(segs)
        k = rng.randrange(1, len(segs))
        trips.append(segs[:k] + rng.sample(elsewhere, 10) + segs[k:])  # away, then back on the route
    entries = sum(len(tr) for tr in trips)
    hours = [rng.randrange(24) for _ in trips]
    t = time.perf_counter()
    for tr, h in zip(trips, hours):
        for k in range(len(tr)):
            sched.decide(tr[k], 0.22 - 0.001 * k, h, tr[:k + 1])
    walk_us = (time.perf_counter() - t) / entries * 1e6
    t = time.perf_counter()
    for tr, h in zip(trips, hours):
        trip = sched.trip()
        for k, s in enumerate(tr):
            trip.enter(s, 0.22 - 0.001 * k, h)
    step_us = (time.perf_counter() - t) / entries * 1e6
    fig.update({"decision_entries": entries, "decide_whole_prefix_us": round(walk_us, 2),
                "trip_enter_us": round(step_us, 3)})
    print(f"  car decision per segment entry ({entries} entries, {len(trips)} trips, half leaving the routes): "
          f"{walk_us:.1f} us walking the whole prefix (goal <= 1000 us), {step_us:.2f} us with Trip.enter "
          f"(one lookup, goal <= 5 us)")
    return fig


if __name__ == "__main__":
    main()
