"""Fleet benchmark of the nightly batch (issue #9).

1. Fleet: ``KERB_FLEET_VEHICLES`` (20) simulated vehicles x ``KERB_FLEET_DAYS`` (90) days in Dublin
   (``../shared/data/dublin/dublin.osm.pbf``; skipped with a message when absent), about
   ``KERB_FLEET_TRIPS_PER_DAY`` (2) trips a day at 1 Hz with CAN. One nightly over the whole
   inbox with 1 and with 2 Dask workers, alternated ``KERB_FLEET_ROUNDS`` (3) times, each on a fresh
   copy of the same network database, with the machine's 2-process ceiling (:func:`bench.ceiling.ceiling`)
   measured before each round: median wall times, the speed-up against the ceiling, median stage
   times, whether every table checksum is identical, and a projection to a daily increment of
   10,000 vehicles from the measured cost per vehicle-day.
2. Vehicle-year: one vehicle, 365 days of 1 Hz GPS + CAN (~300 k fixes), one nightly end to end
   with 1 and with 2 workers (goal <= 120 s on 2 cores).

Simulated inputs (SUMO without walkers, one process per vehicle, ``KERB_FLEET_SIM_PROCS`` (2)
at a time) are cached under ``bench/out/fleet/`` (not committed); their generation time is
reported separately (``simulation``) and is not part of the nightly figures. Each nightly
starts from a copy of the network-only database and an empty export folder, in its own
process (``kerb nightly --workers N``). The machine's load average is recorded with every
run (the 2 cores are shared). Results: ``bench/out/bench_fleet.json``.
Run: ``.venv/bin/python -m bench.bench_fleet``.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from bench.ceiling import ceiling
from bench.child_rss import run_measured

REPO = Path(__file__).resolve().parents[1]
OUT = REPO / "bench" / "out"
WORK = OUT / "fleet"
DUBLIN = Path(os.environ.get("KERB_DUBLIN_PBF", REPO.parent / "shared" / "data" / "dublin" / "dublin.osm.pbf"))

VEHICLES = int(os.environ.get("KERB_FLEET_VEHICLES", "20"))
DAYS = int(os.environ.get("KERB_FLEET_DAYS", "90"))
TRIPS_PER_DAY = float(os.environ.get("KERB_FLEET_TRIPS_PER_DAY", "2"))
YEAR_TRIPS = int(os.environ.get("KERB_YEAR_TRIPS", "500"))
YEAR_DAYS = int(os.environ.get("KERB_YEAR_DAYS", "365"))
SIM_PROCS = int(os.environ.get("KERB_FLEET_SIM_PROCS", "2"))
ROUNDS = int(os.environ.get("KERB_FLEET_ROUNDS", "3"))
#: Vehicles simulated with SUMO (the rest are derived from them, see :func:`_derive`); default all.
DISTINCT = int(os.environ.get("KERB_FLEET_DISTINCT", "0")) or None


def _write_config(root: Path, osm: Path, vehicles: list[str]) -> Path:
    from pipeline.nightly.demo import DBC, SIGNALS

    root.mkdir(parents=True, exist_ok=True)
    parts = [f'[network]\nosm = "{osm}"\nmax_segment_m = 100.0\n']
    for v in vehicles:
        (root / "inbox" / v).mkdir(parents=True, exist_ok=True)
        parts.append(f'[[vehicles]]\nid = "{v}"\ninbox = ["inbox/{v}"]\ngps = ["gps/*.csv"]\ncan = ["can/*.log"]\n'
                     f'dbc = "{DBC}"\nsignals = "{SIGNALS}"\n')
    parts.append('[plan]\nproblems = ["expected"]\n[validate]\ntrips = 0\n[export]\nfolder = "exports"\n')
    cfg = root / "kerb.toml"
    cfg.write_text("\n".join(parts))
    return cfg


def _simulate(db: Path, out: Path, vehicle: str, trips: int, days: int, seed: int) -> dict:
    """Simulate one vehicle's inbox (cached); returns ``{"seconds", "cached"}``."""
    done = out / "manifest.json"
    timing = out.parent / f"{vehicle}.sim_seconds"
    if done.exists():
        return {"seconds": float(timing.read_text()) if timing.exists() else None, "cached": True}
    from pipeline.nightly.demo import simulate_inbox

    shutil.rmtree(out, ignore_errors=True)
    t0 = time.perf_counter()
    simulate_inbox(db, out, vehicle, trips=trips, days=days, seed=seed, pedestrians=False)
    secs = round(time.perf_counter() - t0, 1)
    timing.write_text(str(secs))
    return {"seconds": secs, "cached": False}


def _derive(src: Path, dst: Path, vehicle: str, shift_s: int) -> dict:
    """``vehicle``'s inbox as a copy of another simulated vehicle's, ``shift_s`` seconds later (cached).

    Simulating a vehicle's 90 days takes SUMO minutes; a fleet of 20 is then hours. A derived
    vehicle drives the source's history under its own id, every GPS fix and CAN frame shifted by
    whole seconds (so each file's bytes, hence its SHA-256, are its own and the nightly ingests
    it as new). The nightly does the same work for it as for a simulated one: the same number
    of files, fixes and frames to parse, decode, match, mine, plan and export.
    """
    from datetime import datetime, timedelta, timezone

    done = dst / "manifest.json"
    if done.exists():
        return {"cached": True}
    shutil.rmtree(dst, ignore_errors=True)
    src_id = src.name
    for sub in ("gps", "can"):
        (dst / sub).mkdir(parents=True, exist_ok=True)
    for f in sorted((src / "gps").glob("*.csv")):
        lines = f.read_text().splitlines()
        out = [lines[0]]
        for ln in lines[1:]:
            v, t, rest = ln.split(",", 2)
            ts = datetime.strptime(t, "%Y-%m-%dT%H:%M:%S.%fZ").replace(tzinfo=timezone.utc) + timedelta(seconds=shift_s)
            out.append(f"{vehicle},{ts.strftime('%Y-%m-%dT%H:%M:%S.%f')[:-3]}Z,{rest}")
        (dst / "gps" / f.name.replace(src_id, vehicle, 1)).write_text("\n".join(out) + "\n")
    for f in sorted((src / "can").glob("*.log")):
        # candump lines start with a fixed-width "(1767611750.001254)": shift the whole seconds.
        rows = f.read_bytes().split(b"\n")
        out = [b"(%d%s" % (int(r[1:11]) + shift_s, r[11:]) if r.startswith(b"(") else r for r in rows]
        (dst / "can" / f.name.replace(src_id, vehicle, 1)).write_bytes(b"\n".join(out))
    manifest = json.loads((src / "manifest.json").read_text())
    manifest["derived_from"] = {"vehicle": src_id, "shift_s": shift_s}
    done.write_text(json.dumps(manifest, indent=2, sort_keys=True, default=str) + "\n")
    return {"cached": False}


def _prepare(name: str, osm: Path, vehicles: list[str], trips: int, days: int) -> tuple[Path, Path, dict]:
    """Config, network template DB and simulated inboxes (cached); and the simulation timings."""
    from pipeline.nightly.batch import run_nightly

    root = WORK / name
    cfg = _write_config(root, osm, vehicles)
    template = root / "template.duckdb"
    if not template.exists():
        t0 = time.perf_counter()
        run_nightly(cfg, template)                         # network only: inboxes are empty
        print(f"[{name}] network built in {time.perf_counter() - t0:.1f} s", flush=True)
    t0 = time.perf_counter()
    m = min(DISTINCT or len(vehicles), len(vehicles))
    with ThreadPoolExecutor(max_workers=SIM_PROCS) as ex:  # each simulation is its own process
        sims = list(ex.map(lambda iv: _simulate(template, root / "inbox" / iv[1], iv[1], trips, days, 1000 + iv[0]),
                           enumerate(vehicles[:m])))
    t1 = time.perf_counter()
    for i, v in enumerate(vehicles[m:], start=m):  # 60 s later per generation of copies
        _derive(root / "inbox" / vehicles[i % m], root / "inbox" / v, v, 60 * (i // m))
    derive_s = time.perf_counter() - t1
    wall = time.perf_counter() - t0
    per = [s["seconds"] for s in sims if s["seconds"] is not None]
    sim = {"vehicles": len(vehicles), "simulated": m, "derived": len(vehicles) - m, "derive_s": round(derive_s, 1),
           "trips_per_vehicle": trips, "days": days, "processes": SIM_PROCS,
           "cached": all(s["cached"] for s in sims), "wall_s_this_run": round(wall, 1),
           "cpu_process_s_total": round(sum(per), 1) if per else None,
           "inbox_bytes": sum(f.stat().st_size for f in (root / "inbox").rglob("*") if f.is_file())}
    manifests = [json.loads((root / "inbox" / v / "manifest.json").read_text()).get("summary", {}) for v in vehicles]
    sim["can_frames"] = sum(m.get("can_frames", 0) for m in manifests)
    print(f"[{name}] inputs ready ({wall:.1f} s; simulation {sim['cpu_process_s_total']} process-s in total)",
          flush=True)
    return cfg, template, sim


def _nightly(cfg: Path, template: Path, tag: str, workers: int) -> dict:
    db = template.with_name(f"{tag}.duckdb")
    for p in template.parent.glob(f"{tag}.*"):
        shutil.rmtree(p) if p.is_dir() else p.unlink()
    shutil.copyfile(template, db)
    shutil.rmtree(cfg.parent / "exports", ignore_errors=True)
    cmd = [sys.executable, "-m", "cli.main", "--db", str(db), "--json", "nightly", "--config", str(cfg),
           "--workers", str(workers)]
    load0 = round(os.getloadavg()[0], 2)
    uptime0 = [round(x, 2) for x in os.getloadavg()]  # 1, 5 and 15 min, as `uptime` shows them
    t0 = time.perf_counter()
    cp, peak_mb = run_measured(cmd, capture_output=True, text=True, cwd=REPO, env=dict(os.environ, KERB_PROGRESS="0"))
    wall = time.perf_counter() - t0
    if cp.returncode != 0:
        raise SystemExit(f"nightly failed ({tag}): {cp.stderr[-2000:]}")
    import duckdb

    from pipeline.nightly.state import table_checksums

    con = duckdb.connect(str(db), read_only=True)
    try:
        points = con.execute("SELECT count(*) FROM gps_points").fetchone()[0]
        can_rows = con.execute("SELECT count(*) FROM can_signals").fetchone()[0]
        frames = con.execute("SELECT coalesce(sum(rows_ok), 0) FROM ingested_files WHERE kind = 'can'").fetchone()[0]
        stages = dict(con.execute(
            "SELECT stage, round(sum(epoch(ended_at - started_at)), 2) FROM runs WHERE status = 'ok' GROUP BY 1").fetchall())
        sums = table_checksums(con)
    finally:
        con.close()
    phases = _phases(cp.stdout, wall)
    t1 = time.perf_counter()
    subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, env=dict(os.environ, KERB_PROGRESS="0"))
    noop = time.perf_counter() - t1
    r = {"workers": workers, "wall_s": round(wall, 1), "load_avg_before": load0, "uptime_before": uptime0,
         "uptime_after": [round(x, 2) for x in os.getloadavg()],
         "load_avg_after": round(os.getloadavg()[0], 2), "gps_points": points,
         "can_rows": can_rows, "can_frames_decoded": frames,
         "points_per_s": round(points / wall, 1), "noop_rerun_s": round(noop, 1), "stage_s": stages,
         "phases_s": phases,
         "peak_rss_mb": peak_mb and round(peak_mb, 1),
         "checksums": sums}
    print(f"[{tag}] workers={workers}: {wall:.1f} s, {points} GPS points, {points / wall:.0f} points/s, "
          f"no-op rerun {noop:.1f} s, load average {load0} -> {r['load_avg_after']}", flush=True)
    print(f"[{tag}]   phases (s): {json.dumps(phases)}", flush=True)
    return r


def _phases(stdout: str, wall: float) -> dict:
    """The nightly's own wall-time account (``phases_s`` of its ``--json`` summary) plus ``process``:
    interpreter start-up, imports and exit, i.e. this run's wall time outside ``run_nightly``."""
    try:
        summary = json.loads(stdout)
    except ValueError:
        return {}
    out = dict(summary.get("phases_s", {}))
    out["process"] = round(wall - summary.get("wall_s", wall), 2)
    return out


def main() -> dict:
    """Run both benchmarks (sizes from the environment) and write ``bench/out/bench_fleet.json``."""
    os.environ.setdefault("KERB_PROGRESS", "0")
    OUT.mkdir(parents=True, exist_ok=True)
    res: dict = {"sizes": {"vehicles": VEHICLES, "days": DAYS, "trips_per_day": TRIPS_PER_DAY,
                           "year_trips": YEAR_TRIPS, "year_days": YEAR_DAYS}, "cpus": os.cpu_count()}
    if not DUBLIN.exists():
        print(f"bench_fleet: skipped: {DUBLIN} not present (../shared is absent)")
        res["skipped"] = f"{DUBLIN} absent"
        return res
    if os.environ.get("KERB_SKIP_YEAR") != "1":
        cfg, template, sim = _prepare(f"year_{YEAR_TRIPS}t{YEAR_DAYS}d", DUBLIN, ["year1"], YEAR_TRIPS, YEAR_DAYS)
        runs = {w: _nightly(cfg, template, f"year_w{w}", w) for w in (1, 2)}
        sums = {w: r.pop("checksums") for w, r in runs.items()}
        res["vehicle_year"] = {"simulation": sim, "w1": runs[1], "w2": runs[2], "identical_output": sums[1] == sums[2],
                               "best_wall_s": min(r["wall_s"] for r in runs.values())}
        for w, y in runs.items():
            print(f"vehicle-year, {w} worker(s): {y['gps_points']} fixes, {y['can_frames_decoded']} CAN frames decoded: "
                  f"{y['wall_s']} s end to end (goal <= 120 s on 2 cores)")
        _write(res)
    if os.environ.get("KERB_SKIP_FLEET") != "1":
        vehicles = [f"v{i:02d}" for i in range(VEHICLES)]
        cfg, template, sim = _prepare(f"dublin_{VEHICLES}x{DAYS}d", DUBLIN, vehicles,
                                      max(1, int(TRIPS_PER_DAY * DAYS)), DAYS)
        res["fleet"] = _fleet(cfg, template, sim, len(vehicles), DAYS)
        _write(res)
    return res


def projection(stage_s: dict, speedup: float, n_vehicles: int, days: int, peak_rss_mb: float,
               fleet: int = 10_000) -> dict:
    """A daily increment for ``fleet`` vehicles from the measured serial stage seconds.

    Ingest and matching grow with the data (per vehicle-day); mining, planning and export are
    redone for every vehicle whose trips changed (per vehicle, whatever its history). A daily
    increment is one day per vehicle, so it costs ``fleet x (per vehicle-day + per vehicle)``
    worker-seconds; N workers take that / (N x the measured 2-worker efficiency speed-up / 2).
    """
    per_day = sum(v for k, v in stage_s.items() if k.startswith(("ingest", "match")))
    per_vehicle = sum(v for k, v in stage_s.items() if not k.startswith(("ingest", "match", "network")))
    vd = per_day / (n_vehicles * days)
    veh = per_vehicle / n_vehicles
    serial_h = fleet * (vd + veh) / 3600
    eff = speedup / 2
    return {"vehicle_day_s": round(vd, 4), "vehicle_s": round(veh, 3), "daily_1_worker_h": round(serial_h, 2),
            "daily_one_machine_2_workers_h": round(serial_h / speedup, 2),
            **{f"daily_{n}_workers_h": round(serial_h / (n * eff), 3) for n in (8, 32, 128)},
            "two_worker_efficiency": round(eff, 3), "peak_rss_mb_per_process": peak_rss_mb}


#: Wall-time phases (see :mod:`pipeline.nightly.timing`) that grow with the data (per vehicle-day),
#: with the vehicles whose trips changed (per vehicle), or not at all (per batch).
PER_DAY_PHASES = ("ingest", "match")
PER_VEHICLE_PHASES = ("mine", "plan", "validate", "export")


def projection_from_phases(phases: dict, speedup: float, n_vehicles: int, days: int, peak_rss_mb: float,
                           fleet: int = 10_000) -> dict:
    """A daily increment for ``fleet`` vehicles from a 1-worker nightly's whole wall time.

    Unlike :func:`projection` (stage runs only), every second of the batch is assigned:
    ingest and matching phases per vehicle-day, mining to export per vehicle, the rest
    (start-up, cluster, snapshot, process) once per batch.
    """
    per_day = sum(v for k, v in phases.items() if k.split(".")[0] in PER_DAY_PHASES)
    per_vehicle = sum(v for k, v in phases.items() if k.split(".")[0] in PER_VEHICLE_PHASES)
    fixed = sum(phases.values()) - per_day - per_vehicle
    vd, veh = per_day / (n_vehicles * days), per_vehicle / n_vehicles
    work_h = fleet * (vd + veh) / 3600
    eff = speedup / 2
    return {"vehicle_day_s": round(vd, 4), "vehicle_s": round(veh, 3), "batch_fixed_s": round(fixed, 1),
            "daily_1_worker_h": round(work_h + fixed / 3600, 2),
            "daily_one_machine_2_workers_h": round(work_h / speedup + fixed / 3600, 2),
            **{f"daily_{n}_workers_h": round(work_h / (n * eff) + fixed / 3600, 3) for n in (8, 32, 128)},
            "two_worker_efficiency": round(eff, 3), "peak_rss_mb_per_process": peak_rss_mb}


def _fleet(cfg: Path, template: Path, sim: dict, n_vehicles: int, days: int) -> dict:
    """1 and 2 workers alternated ROUNDS times, the 2-process ceiling measured between them."""
    from statistics import median

    runs = {1: [], 2: []}
    ceilings = []
    sums = {}
    for k in range(ROUNDS):
        ceilings.append(dict(ceiling(), load_avg=round(os.getloadavg()[0], 2)))
        for w in (1, 2) if k % 2 == 0 else (2, 1):
            r = _nightly(cfg, template, f"w{w}", w)
            got = r.pop("checksums")
            r["identical_to_first_run"] = sums.setdefault("first", got) == got
            sums.setdefault(w, got)
            runs[w].append(r)
            # what is done so far, in case the machine is too busy for every round to finish
            (OUT / "bench_fleet_partial.json").write_text(json.dumps({"runs": runs, "ceilings": ceilings}, indent=2))
    m1, m2 = median(r["wall_s"] for r in runs[1]), median(r["wall_s"] for r in runs[2])
    ceil = median(c["speedup"] for c in ceilings)
    speedup = m1 / m2
    c1, c2 = sums[1], sums[2]
    stage_w1 = {st: median(r["stage_s"].get(st, 0.0) for r in runs[1]) for st in runs[1][0]["stage_s"]}
    stage_w2 = {st: median(r["stage_s"].get(st, 0.0) for r in runs[2]) for st in runs[2][0]["stage_s"]}
    phase_w = {w: {ph: median(r["phases_s"].get(ph, 0.0) for r in runs[w])
                   for ph in sorted({p for r in runs[w] for p in r["phases_s"]})} for w in (1, 2)}
    rss = max(r.get("peak_rss_mb") or 0 for r in runs[1] + runs[2])
    proj = projection(stage_w1, speedup, n_vehicles, days, rss)
    proj_all = projection_from_phases(phase_w[1], speedup, n_vehicles, days, rss)
    out = {"simulation": sim, "runs": runs, "ceilings": ceilings, "median_wall_s": {"1": m1, "2": m2},
           "speedup_2_vs_1": round(speedup, 3), "ceiling_2_process": ceil,
           "share_of_ceiling": round((speedup - 1) / (ceil - 1), 3) if ceil > 1 else None,
           "speedup_over_ceiling": round(speedup / ceil, 3),
           "stage_s_median": {"1": stage_w1, "2": stage_w2},
           "phases_s_median": {str(w): v for w, v in phase_w.items()},
           "identical_output": c1 == c2, "tables_differing": sorted(t for t in set(c1) | set(c2) if c1.get(t) != c2.get(t)),
           "projection": proj, "projection_whole_wall": proj_all}
    print(f"fleet {n_vehicles} x {days} d: median wall 1 worker {m1:.1f} s, 2 workers {m2:.1f} s "
          f"(x{speedup:.2f}); 2-process ceiling now x{ceil:.2f} (runs {[c['speedup'] for c in ceilings]}, "
          f"CPU/wall of the task alone {[c['cpu_per_wall'] for c in ceilings]}: 1.0 = one thread); "
          f"speed-up / ceiling {speedup / ceil:.2f}; identical tables: {c1 == c2}")
    print(f"  stage seconds (median), 1 worker: {json.dumps(stage_w1)}")
    print(f"  stage seconds (median), 2 workers: {json.dumps(stage_w2)}")
    for w in (1, 2):
        print(f"  wall-time phases (median s), {w} worker(s): {json.dumps(phase_w[w])}")
    print(f"  projection (stage runs): {json.dumps(proj)}")
    print(f"  projection (whole wall time): {json.dumps(proj_all)}")
    return out


def _write(res: dict) -> None:
    (OUT / "bench_fleet.json").write_text(json.dumps(res, indent=2, default=str))


if __name__ == "__main__":
    main()
