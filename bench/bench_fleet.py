"""Fleet benchmark of the nightly batch (issue #9).

1. Fleet: ``KERB_FLEET_VEHICLES`` (20) simulated vehicles x ``KERB_FLEET_DAYS`` (90) days in Dublin
   (``../shared/data/dublin/dublin.osm.pbf``; skipped with a message when absent), about
   ``KERB_FLEET_TRIPS_PER_DAY`` (2) trips a day at 1 Hz with CAN. One nightly over the whole
   inbox with 1 and with 2 Dask workers, each on a fresh copy of the same network database:
   end-to-end wall time, GPS points per second, and whether every table checksum is identical.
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
    with ThreadPoolExecutor(max_workers=SIM_PROCS) as ex:  # each simulation is its own process
        sims = list(ex.map(lambda iv: _simulate(template, root / "inbox" / iv[1], iv[1], trips, days, 1000 + iv[0]),
                           enumerate(vehicles)))
    wall = time.perf_counter() - t0
    per = [s["seconds"] for s in sims if s["seconds"] is not None]
    sim = {"vehicles": len(vehicles), "trips_per_vehicle": trips, "days": days, "processes": SIM_PROCS,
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
    t0 = time.perf_counter()
    cp = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, env=dict(os.environ, KERB_PROGRESS="0"))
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
    t1 = time.perf_counter()
    subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, env=dict(os.environ, KERB_PROGRESS="0"))
    noop = time.perf_counter() - t1
    r = {"workers": workers, "wall_s": round(wall, 1), "load_avg_before": load0, "gps_points": points,
         "can_rows": can_rows, "can_frames_decoded": frames,
         "points_per_s": round(points / wall, 1), "noop_rerun_s": round(noop, 1), "stage_s": stages,
         "checksums": sums}
    print(f"[{tag}] workers={workers}: {wall:.1f} s, {points} GPS points, {points / wall:.0f} points/s, "
          f"no-op rerun {noop:.1f} s", flush=True)
    return r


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
        one = _nightly(cfg, template, "w1", 1)
        two = _nightly(cfg, template, "w2", 2)
        c1, c2 = one.pop("checksums"), two.pop("checksums")
        same = c1 == c2
        res["fleet"] = {"simulation": sim, "w1": one, "w2": two, "identical_output": same,
                        "tables_compared": len(c1),
                        "tables_differing": sorted(t for t in set(c1) | set(c2) if c1.get(t) != c2.get(t)),
                        "speedup_2_vs_1": round(one["wall_s"] / two["wall_s"], 2)}
        print(f"fleet: 1 worker {one['wall_s']} s, 2 workers {two['wall_s']} s, identical tables: {same}")
        _write(res)
    return res


def _write(res: dict) -> None:
    (OUT / "bench_fleet.json").write_text(json.dumps(res, indent=2, default=str))


if __name__ == "__main__":
    main()
