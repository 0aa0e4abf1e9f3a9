"""Car runtime benchmark (``python -m bench car``): online matching, latency, throughput, memory,
decisions vs validation's shipped rule, export geometry size.

1. Kubicka (``../shared/data/kubicka``): each real track replayed as NMEA 0183 sentences through
   the runtime's reader and online matcher on the geometry section of its network's segments
   near the track (within ``CORRIDOR_M``; the car only ever has a corridor). Per fix, the online
   segment (the filter's head, answered at once, and the fixed-lag smoothed one) against kerb's
   offline HMM (``pipeline.match``) on the same track; by length, the online path against the
   hand-checked truth (precision, recall, :func:`pipeline.match.evaluate.score_trip`).
2. Dublin (``../shared/data/dublin``): a driver simulated in SUMO (GPS CSV + candump with kerb's
   DBC); the export (h-13a's trie policy, signed) is planned from the training trips, and each
   held-out trip's own GPS and CAN streams go through the whole runtime. Against validation's
   ``shipped`` rule — the same file through :meth:`pipeline.vehicle.VehicleSchedule.decide` at
   every true segment entry, with the true prefix and the true energy left — the share of
   segments whose x agrees. Closed loop: the battery follows the runtime's own modes (the
   segment's true EV energy drawn while it says ``ev``): trips over budget. Latency fix ->
   decision (median, p99), throughput (fixes/s on one core, CSV + CAN parsing included), peak
   traced memory.
3. The geometry section's bytes for 100 stored routes on Dublin.

The runtime against the replay's own shipped decisions (``kerb validate --record-streams``) is
:mod:`bench.bench_car_replay` (``python -m bench car`` runs both).

Results go to ``bench/out/bench_car.json``. ``KERB_BENCH_CAR_TRACKS`` limits the Kubicka tracks,
``KERB_BENCH_CAR_TRIPS`` the held-out Dublin trips (default 12).
"""

from __future__ import annotations

import io
import json
import os
import shutil
import statistics
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pandas as pd

from tests.history import plan_from_truth
from tests.kubicka import kubicka_track

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
OUT = HERE / "out"
WORK = OUT / "car"
SHARED = REPO.parent / "shared"
KUBICKA = SHARED / "data" / "kubicka"
DUBLIN = SHARED / "data" / "dublin" / "dublin.osm.pbf"
BUDGET = 0.22


def _pct(v, q):
    return float(np.percentile(np.asarray(v, float), q)) if len(v) else float("nan")


# -- 1. Kubicka -------------------------------------------------------------------------------

def kubicka(n_tracks: int | None = None) -> dict | None:
    from tests.kubicka import track_dirs

    if not KUBICKA.exists():
        print(f"kubicka: skipped ({KUBICKA} absent)")
        return None
    dirs = track_dirs(KUBICKA)[:n_tracks]
    rows = []
    for d in dirs:
        r = kubicka_track(d, WORK / "kubicka")
        rows.append(r)
        print(f"  {r['track']}: {r['fixes']:5d} fixes, agree head {r['agree_head']:.3f} lag {r['agree_lag']:.3f}; "
              f"P/R lag {r['precision_lag']:.3f}/{r['recall_lag']:.3f} (offline {r['precision_offline']:.3f}/"
              f"{r['recall_offline']:.3f}); {r['fixes_per_s']:.0f} fixes/s, p99 {r['latency_us_p99']:.0f} us",
              flush=True)
    fixes = sum(r["fixes"] for r in rows)
    w = lambda k: sum(r[k] * r["fixes"] for r in rows) / fixes  # noqa: E731 - fix-weighted mean
    summary = {"tracks": len(rows), "fixes": fixes, "agree_head": w("agree_head"), "agree_lag": w("agree_lag"),
               "precision_lag_median": statistics.median(r["precision_lag"] for r in rows),
               "recall_lag_median": statistics.median(r["recall_lag"] for r in rows),
               "precision_head_median": statistics.median(r["precision_head"] for r in rows),
               "recall_head_median": statistics.median(r["recall_head"] for r in rows),
               "precision_offline_median": statistics.median(r["precision_offline"] for r in rows),
               "recall_offline_median": statistics.median(r["recall_offline"] for r in rows),
               "fixes_per_s_min": min(r["fixes_per_s"] for r in rows),
               "latency_us_p99_max": max(r["latency_us_p99"] for r in rows)}
    print(f"kubicka {len(rows)} tracks, {fixes} fixes: online = offline on {summary['agree_head']:.3f} of fixes "
          f"(head, no wait) / {summary['agree_lag']:.3f} (lag 5 fixes); median P/R vs truth "
          f"{summary['precision_lag_median']:.3f}/{summary['recall_lag_median']:.3f} (offline "
          f"{summary['precision_offline_median']:.3f}/{summary['recall_offline_median']:.3f}); slowest track "
          f"{summary['fixes_per_s_min']:.0f} fixes/s (goal >= 1000)")
    return {"summary": summary, "tracks": rows}


# -- 2. Dublin: the whole runtime on simulated drives ------------------------------------------

def dublin_world(work: Path, trips: int = 40, held_out: int = 12, seed: int = 11) -> dict:
    """Network (reused when ``work`` has one), a simulated driver, the export of the training trips."""
    from pipeline.db import connect
    from pipeline.export.stage import export_vehicle
    from pipeline.keys import init_keys
    from pipeline.network import build_network
    from pipeline.simulate.stage import DriveConfig, simulate_from_db

    work.mkdir(parents=True, exist_ok=True)
    base = work / "network.duckdb"
    if not base.exists():
        con = connect(base)
        try:
            build_network(con, DUBLIN, max_segment_m=100.0)
        finally:
            con.close()
    run = work / f"seed{seed}"
    done = run / "world.json"
    if done.exists():  # a history simulated by an earlier run with the same parameters
        meta = json.loads(done.read_text())
        if meta["trips"] == trips and meta["held_out"] == held_out:
            return _world(run, meta)
    if run.exists():
        shutil.rmtree(run)
    run.mkdir()
    db = run / "kerb.duckdb"
    shutil.copyfile(base, db)
    con = connect(db)
    try:
        cfg = DriveConfig(vehicle_id="dub1", out_dir=run / "sim", routes=4, trips=trips, days=trips // 2, seed=seed,
                          pedestrians=False)
        simulate_from_db(con, cfg)
        truth = pd.read_parquet(run / "sim" / "truth" / "segments.parquet").dropna(subset=["segment_id"])
        truth["seq"] = truth.groupby("trip_id").cumcount()
        tinfo = pd.read_parquet(run / "sim" / "truth" / "trips.parquet").sort_values("t_start")
        test_ids = [str(t) for t in tinfo["trip_id"].iloc[-held_out:]]
        plan_from_truth(con, "dub1", truth[~truth["trip_id"].isin(test_ids)], sorted(set(truth["segment_id"])), seed)
        keys = init_keys(run / "keys")
        info = export_vehicle(con, "dub1", run / "dub1.kerb", key=keys["private_key"])
    finally:
        con.close()
    meta = {"trips": trips, "held_out": held_out, "info": info, "public_key": keys["public_key"], "test_ids": test_ids}
    done.write_text(json.dumps(meta, default=str))
    return _world(run, meta)


def _world(run: Path, meta: dict) -> dict:
    truth = pd.read_parquet(run / "sim" / "truth" / "segments.parquet").dropna(subset=["segment_id"])
    truth["seq"] = truth.groupby("trip_id").cumcount()
    return {"run": run, "export": Path(meta["info"]["path"]), "info": meta["info"], "public_key": meta["public_key"],
            "truth": truth, "trips": pd.read_parquet(run / "sim" / "truth" / "trips.parquet").sort_values("t_start"),
            "test_ids": meta["test_ids"], "steps": pd.read_parquet(run / "sim" / "truth" / "steps.parquet")}


def _trip_streams(world: dict, trip) -> tuple[str, str]:
    """The trip's own rows of its day's GPS CSV and candump log (with 5 s either side)."""
    t0, t1 = trip["t_start"].timestamp() - 5, trip["t_end"].timestamp() + 5
    sim = world["run"] / "sim"
    gps = (sim / trip["gps_file"]).read_text().splitlines()
    keep = [gps[0]] + [line for line in gps[1:] if t0 <= pd.Timestamp(line.split(",")[1]).timestamp() <= t1]
    can = (sim / trip["can_file"]).read_text().splitlines()
    frames = [line for line in can if t0 <= float(line[1:line.index(")")]) <= t1]
    return "\n".join(keep) + "\n", "\n".join(frames) + "\n"


def shipped_reference(sched, truth_trip: pd.DataFrame, steps: pd.DataFrame, hour: int) -> dict[str, float]:
    """Validation's ``shipped`` rule on the true trip: the file's x at every true segment entry,
    with the true prefix and the true energy left (budget minus the pack energy drawn before entry)."""
    st = steps.sort_values("t")
    cum = np.cumsum(st["elec_wh"].to_numpy()) / 1000.0
    ts = (pd.to_datetime(st["t"], utc=True) - pd.Timestamp(0, tz="UTC")).dt.total_seconds().to_numpy()
    out, prefix = {}, []
    for _, r in truth_trip.sort_values("seq").iterrows():
        seg = r["segment_id"]
        if prefix and prefix[-1] == seg:
            continue
        prefix.append(seg)
        k = np.searchsorted(ts, r["t_enter"].timestamp(), side="left") - 1
        used = float(cum[k]) if k >= 0 else 0.0
        if seg not in out:
            out[seg] = float(sched.decide(seg, max(BUDGET - used, 0.0), hour, list(prefix)))
    return out


def dublin(held_out: int = 12) -> dict | None:
    from pipeline.car.energy import CanEnergy
    from pipeline.car.loop import run
    from pipeline.car.runtime import CarRuntime
    from pipeline.car.session import open_session
    from pipeline.car.streams import Fix
    from pipeline.vehicle import VehicleSchedule

    if not DUBLIN.exists():
        print(f"dublin: skipped ({DUBLIN} absent)")
        return None
    t0 = time.perf_counter()
    world = dublin_world(WORK / "dublin", trips=max(40, 3 * held_out), held_out=held_out)
    print(f"dublin: history simulated and exported in {time.perf_counter() - t0:.0f} s "
          f"({world['info']['bytes']} B, geometry {world['info']['geometry_bytes']} B)", flush=True)
    sched = VehicleSchedule.load(world["export"])
    per_trip, lat_us, cpu_us, entry_us, fixes_total, wall_total, fixes_nocan, wall_nocan = [], [], [], [], 0, 0.0, 0, 0.0
    trips = world["trips"].set_index("trip_id")
    for tid in world["test_ids"]:
        trip = trips.loc[tid]
        gps, can = _trip_streams(world, trip)
        s = open_session(world["export"], "-", public_key=world["public_key"], gps_lines=io.StringIO(gps),
                         can_lines=io.StringIO(can), dbc=world["run"] / "sim" / "kerb_phev.dbc",
                         signals=world["run"] / "sim" / "kerb_phev_signals.toml", budget_kwh=BUDGET)
        got: list[dict] = []
        orig = s.runtime.on_fix

        def timed(fx, _orig=orig, _rt=s.runtime):
            asked = len(_rt.decided) + len(_rt.peeked)
            a, c = time.perf_counter(), time.thread_time()
            d = _orig(fx)
            us, cpu = (time.perf_counter() - a) * 1e6, (time.thread_time() - c) * 1e6
            lat_us.append(us)
            cpu_us.append(cpu)
            if len(_rt.decided) + len(_rt.peeked) > asked:  # the plan was asked (a segment entered or looked ahead at)
                entry_us.append(cpu)
            return d

        s.runtime.on_fix = timed
        st = run(s.runtime, s.fixes, s.readings, lambda line: got.append(json.loads(line)))
        # The same trip with its battery readings decoded beforehand: the runtime alone.
        s2 = open_session(world["export"], "-", public_key=world["public_key"], gps_lines=io.StringIO(gps),
                          energy=None, budget_kwh=BUDGET)
        readings = list(CanEnergy(world["run"] / "sim" / "kerb_phev.dbc", world["run"] / "sim" / "kerb_phev_signals.toml",
                                  speed=False).readings(io.StringIO(can)))
        s2.runtime.energy_source = True
        st2 = run(s2.runtime, s2.fixes, readings, lambda line: None)
        fixes_nocan += st2.fixes
        wall_nocan += st2.wall_s
        fixes_total += st.fixes
        wall_total += st.wall_s
        hour = int(pd.Timestamp(trip["t_start"]).tz_convert("UTC").hour)
        ref = shipped_reference(sched, world["truth"][world["truth"]["trip_id"] == tid],
                                world["steps"][world["steps"]["trip_id"] == tid], hour)
        mine_x: dict[str, float] = {}
        for d in got:
            if d["segment_id"] in ref and d["x"] is not None and d["segment_id"] not in mine_x:
                mine_x[d["segment_id"]] = d["x"]
        common = [sg for sg in ref if sg in mine_x]
        exact = sum(abs(mine_x[sg] - ref[sg]) <= 1e-6 for sg in common)
        close = sum(abs(mine_x[sg] - ref[sg]) <= 0.05 for sg in common)
        # Closed loop: the battery follows the runtime's own modes.
        tt = world["truth"][world["truth"]["trip_id"] == tid]
        ev_rate = {r["segment_id"]: (r["ev_kwh"] if pd.notna(r["ev_kwh"]) else 0.00015 * r["length_m"])
                   / max((r["t_exit"] - r["t_enter"]).total_seconds(), 1.0) for _, r in tt.iterrows()}
        rt = CarRuntime(s.runtime.policy)
        used = 0.0
        for line in gps.splitlines()[1:]:
            f = line.split(",")
            t = pd.Timestamp(f[1]).timestamp()
            rt.on_energy(t, used)
            d = rt.on_fix(Fix(t, float(f[2]), float(f[3]), float(f[4]) / 3.6))
            if d["mode"] == "ev":
                used += ev_rate.get(d["segment_id"], 0.00015 * 100 / 8)
        per_trip.append({"trip": tid, "segments": len(ref), "located": len(common), "x_equal": exact,
                         "x_within_0.05": close, "ev_decisions": sum(d["mode"] == "ev" for d in got),
                         "closed_loop_used_kwh": used, "overrun_kwh": max(0.0, used - BUDGET),
                         "fixes": st.fixes})
        print(f"  {tid}: {len(common)}/{len(ref)} segments located, x equal on {exact} ({close} within 0.05); "
              f"closed loop {used:.4f} kWh of {BUDGET}", flush=True)
    seg_n = sum(r["located"] for r in per_trip)
    summary = {"trips": len(per_trip), "segments": sum(r["segments"] for r in per_trip), "located": seg_n,
               "x_equal_share": sum(r["x_equal"] for r in per_trip) / max(seg_n, 1),
               "x_within_0.05_share": sum(r["x_within_0.05"] for r in per_trip) / max(seg_n, 1),
               "overruns": sum(r["overrun_kwh"] > 1e-9 for r in per_trip),
               "max_used_over_budget": max(r["closed_loop_used_kwh"] for r in per_trip) / BUDGET,
               "latency_us_median": _pct(lat_us, 50), "latency_us_p99": _pct(lat_us, 99),
               "latency_us_max": max(lat_us, default=float("nan")),
               "cpu_latency_us_median": _pct(cpu_us, 50), "cpu_latency_us_p99": _pct(cpu_us, 99),
               "cpu_latency_us_max": max(cpu_us, default=float("nan")),
               "entry_cpu_latency_us_median": _pct(entry_us, 50), "entry_cpu_latency_us_p99": _pct(entry_us, 99),
               "fixes_per_s_with_can": fixes_total / max(wall_total, 1e-9),
               "fixes_per_s_without_can": fixes_nocan / max(wall_nocan, 1e-9),
               "export_bytes": world["info"]["bytes"], "geometry_bytes": world["info"]["geometry_bytes"]}
    print(f"dublin {summary['trips']} held-out trips: x equal to the shipped rule on {summary['x_equal_share']:.3f} "
          f"of {seg_n} located segments ({summary['x_within_0.05_share']:.3f} within 0.05); closed-loop overruns "
          f"{summary['overruns']}; fix->decision median {summary['latency_us_median']:.0f} us, p99 "
          f"{summary['latency_us_p99']:.0f} us, max {summary['latency_us_max']:.0f} us wall (other processes' time slices "
          f"included); CPU time median {summary['cpu_latency_us_median']:.0f} us, p99 {summary['cpu_latency_us_p99']:.0f} us, "
          f"max {summary['cpu_latency_us_max']:.0f} us (fixes asking the plan: median "
          f"{summary['entry_cpu_latency_us_median']:.0f} us, p99 {summary['entry_cpu_latency_us_p99']:.0f} us); "
          f"{summary['fixes_per_s_with_can']:.0f} fixes/s incl. CSV + CAN decoding, "
          f"{summary['fixes_per_s_without_can']:.0f} fixes/s with the battery readings decoded beforehand (goal >= 1000)")
    return {"summary": summary, "trips": per_trip}


# -- 3. size of the geometry section for 100 stored routes ------------------------------------

def geometry_size(n_routes: int = 100, seed: int = 0) -> dict | None:
    """Bytes of the section for the segments of ``n_routes`` random 1.5-5 km routes on Dublin."""
    import networkx as nx

    from pipeline.car.geometry import decode, encode
    from pipeline.db import connect

    base = WORK / "dublin" / "network.duckdb"
    if not base.exists():
        print("geometry size: skipped (no Dublin network built)")
        return None
    con = connect(base, read_only=True)
    try:
        succ = con.execute("SELECT segment_id, next_segment_id FROM segment_successors").fetchall()
        length = dict(con.execute("SELECT segment_id, length_m FROM segments").fetchall())
        g = nx.DiGraph()
        g.add_weighted_edges_from((a, b, length.get(b, 50.0)) for a, b in succ)
        rng = np.random.default_rng(seed)
        nodes = sorted(g.nodes)
        routes: list[list[str]] = []
        while len(routes) < n_routes:
            a = nodes[int(rng.integers(len(nodes)))]
            dist, paths = nx.single_source_dijkstra(g, a, cutoff=5000.0)
            far = [b for b, d in dist.items() if 1500.0 <= d <= 5000.0]
            if far:
                routes.append(paths[far[int(rng.integers(len(far)))]])
        segs = {s for r in routes for s in r}
        t = time.perf_counter()
        section = encode(con, segs)
        enc_s = time.perf_counter() - t
    finally:
        con.close()
    t = time.perf_counter()
    geo = decode(section)
    dec_s = time.perf_counter() - t
    out = {"routes": n_routes, "route_segments": len(segs), "section_segments": len(geo), "bytes": len(section),
           "bytes_per_segment": len(section) / len(geo), "encode_s": enc_s, "decode_s": dec_s}
    print(f"geometry section for {n_routes} routes: {len(segs)} segments + successors = {len(geo)}, "
          f"{len(section) / 1024:.1f} KiB ({out['bytes_per_segment']:.1f} B/segment), decode {dec_s * 1000:.0f} ms")
    return out


def main() -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    n = os.environ.get("KERB_BENCH_CAR_TRACKS")
    res = {"kubicka": kubicka(int(n) if n else None)}
    res["dublin"] = dublin(int(os.environ.get("KERB_BENCH_CAR_TRIPS", "12")))
    res["geometry_100_routes"] = geometry_size()
    (OUT / "bench_car.json").write_text(json.dumps(res, indent=2, default=float) + "\n")
    print(f"-> {OUT / 'bench_car.json'}")


if __name__ == "__main__":
    main()
