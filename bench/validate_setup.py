"""The Dublin validation set-up, built from the repository alone (seeded, cached).

One history = one simulated driver on ``../shared/data/dublin/dublin.osm.pbf``, built with the
pipeline's own CLI steps, each in its own process (libsumo runs one simulation per process):

1. ``kerb network build dublin.osm.pbf`` (once for every history: ``val_dublin_network.duckdb``,
   copied as the start of each history's database; its SUMO net stays beside the original);
2. ``kerb simulate drives --vehicle car4 --trips N --seed S --no-pedestrians --home-near LAT,LON
   --home-radius-m 500 --dest-radius-m 2000`` (validation adds its own walkers; the pedestrian
   day of the simulator is not needed). The point is the centroid of the footfall counters
   (``footfall_counter_locations.csv``, in the city core): the counters' density kernel reaches
   450 m (``pipeline.ingest.density.stage``), so a driver anywhere in Dublin mostly drives where no
   pedestrian is measured (seed 4 unplaced: 45 of 50 held-out trips passed none) and the
   validation would compare strategies on a handful of trips. Home within 500 m and
   destinations within 2 km of the core put every habitual route through it, as in the paper's
   case study;
3. ``kerb ingest gps``, ``kerb ingest can`` (the simulator's DBC and signal map), ``kerb ingest
   density`` with the real footfall counts and the counter locations;
4. ``kerb match``, ``kerb mine``.

The database is written to a temporary name and renamed when the last step has finished, so a
killed build never leaves a half-built database behind that a later run would take as done.
``python -m bench.validate_setup [--seed S] [--trips N] [--days D]`` builds one and prints its path.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
OUT = REPO / "bench" / "out"
SHARED = REPO.parent / "shared" / "data" / "dublin"
DUBLIN = SHARED / "dublin.osm.pbf"
FOOTFALL = SHARED / "footfall_2023_hourly.csv"
LOCATIONS = SHARED / "footfall_counter_locations.csv"
VEHICLE = "car4"

#: The two histories of issue #10: (seed, trips, days, held-out trips).
HEADLINE = (4, 160, 60, 50)
SECOND = (11, 40, 15, 5)

#: Where the driver lives and goes (m around the counters' centroid), see the module docstring.
HOME_RADIUS_M = 500.0
DEST_RADIUS_M = 2000.0


def counters_centre(path: Path = LOCATIONS) -> tuple[float, float]:
    """(lat, lon) centroid of the footfall counters (the mean of their coordinates)."""
    import csv

    with path.open(newline="", encoding="utf-8-sig") as f:
        rows = [(float(r["Latitude"]), float(r["Longitude"])) for r in csv.DictReader(f)]
    if not rows:
        raise ValueError(f"{path}: no counter locations")
    return (round(sum(r[0] for r in rows) / len(rows), 6), round(sum(r[1] for r in rows) / len(rows), 6))


def _kerb(db: Path, *args: str, log: Path | None = None) -> dict:
    """One ``kerb`` CLI call in its own process; its JSON answer."""
    cmd = [sys.executable, "-m", "cli.main", "--db", str(db), "--json", *args]
    t0 = time.perf_counter()
    cp = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, env=dict(os.environ, KERB_PROGRESS="0"))
    if log is not None:
        with log.open("a") as f:
            f.write(f"{' '.join(args[:2])}: rc {cp.returncode}, {time.perf_counter() - t0:.1f} s\n")
    if cp.returncode != 0:
        tail = cp.stderr.strip().splitlines()[-1:] or [f"exit {cp.returncode}"]
        raise RuntimeError(f"kerb {' '.join(args[:2])} failed: {tail[0]}")
    return json.loads(cp.stdout) if cp.stdout.strip() else {}


def history_path(seed: int, trips: int) -> Path:
    """Where the history of ``seed`` / ``trips`` is cached."""
    return OUT / f"val_dublin_core_seed{seed}_t{trips}.duckdb"


def network_db() -> Path:
    """The built Dublin network (cached; every history starts from a copy of it)."""
    db = OUT / "val_dublin_network.duckdb"
    if not db.exists():
        if not DUBLIN.exists():
            raise FileNotFoundError(f"{DUBLIN}: the Dublin extract (../shared) is needed for the validation set-up")
        OUT.mkdir(parents=True, exist_ok=True)
        tmp = db.with_name(db.stem + ".building.duckdb")
        tmp.unlink(missing_ok=True)
        _kerb(tmp, "network", "build", str(DUBLIN))
        # The SUMO net lives beside the database that built it; keep that folder by its final
        # name and let the stored path point there.
        from pipeline.db import artefact_dir, connect

        final_dir = artefact_dir(db)
        shutil.rmtree(final_dir, ignore_errors=True)
        os.replace(artefact_dir(tmp), final_dir)
        con = connect(tmp)
        try:
            con.execute("UPDATE network_meta SET value = replace(value, ?, ?) WHERE key = 'sumo_net'",
                        [str(artefact_dir(tmp)), str(final_dir)])
            con.execute("CHECKPOINT")
        finally:
            con.close()
        os.replace(tmp, db)
    return db


def build_history(seed: int, trips: int, days: int, vehicle: str = VEHICLE, workers: int = 1) -> tuple[Path, dict]:
    """Build (or find) the seeded history's database; ``(path, facts)`` where facts say whether
    it was cached and how long each step took."""
    db = history_path(seed, trips)
    if db.exists():
        _check_cached(db, {"seed": seed, "trips": trips, "days": days, "vehicle": vehicle})
        return db, {"cached": True}
    net = network_db()
    work = db.with_suffix(".work")
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    tmp = work / "building.duckdb"
    shutil.copyfile(net, tmp)
    log = work / "steps.log"
    sim = work / "sim"
    facts: dict = {"cached": False, "seed": seed, "trips": trips, "days": days, "vehicle": vehicle}
    t0 = time.perf_counter()
    lat, lon = counters_centre()
    s = _kerb(tmp, "simulate", "drives", "--vehicle", vehicle, "--out", str(sim), "--trips", str(trips),
              "--days", str(days), "--seed", str(seed), "--no-pedestrians", "--home-near", f"{lat},{lon}",
              "--home-radius-m", str(HOME_RADIUS_M), "--dest-radius-m", str(DEST_RADIUS_M), log=log)
    facts["simulated_trips"] = s.get("trips")
    facts["placement"] = s.get("placement")
    gps = sorted(str(p) for p in (sim / "gps").glob("*.csv"))
    can = sorted(str(p) for p in (sim / "can").glob("*.log*"))
    _kerb(tmp, "ingest", "gps", *gps, "--vehicle", vehicle, log=log)
    _kerb(tmp, "ingest", "can", *can, "--vehicle", vehicle, "--dbc", str(sim / "kerb_phev.dbc"),
          "--signals", str(sim / "kerb_phev_signals.toml"), log=log)
    _kerb(tmp, "ingest", "density", str(FOOTFALL), "--locations", str(LOCATIONS), log=log)
    _kerb(tmp, "match", "--workers", str(workers), log=log)
    _kerb(tmp, "mine", "--workers", str(workers), log=log)
    facts["build_wall_s"] = round(time.perf_counter() - t0, 1)
    (work / "facts.json").write_text(json.dumps(facts, indent=1))
    facts_path(db).write_text(json.dumps(facts, indent=1))
    os.replace(tmp, db)
    return db, facts


def facts_path(db: Path) -> Path:
    """The build facts kept beside a built history (the ``.work`` folder may be cleaned away)."""
    return db.with_suffix(".facts.json")


def _check_cached(db: Path, asked: dict) -> None:
    """Refuse a cached history built with other settings than ``asked``: the cache name holds
    seed and trips only, so the days (or the vehicle) of an earlier build must match too."""
    for p in (facts_path(db), db.with_suffix(".work") / "facts.json"):
        if p.exists():
            built = json.loads(p.read_text())
            differ = {k: (built[k], v) for k, v in asked.items() if k in built and built[k] != v}
            if differ:
                what = ", ".join(f"{k} {b} (asked {a})" for k, (b, a) in differ.items())
                raise ValueError(f"{db}: cached history was built with {what}; remove it to rebuild")
            return


def pedestrian_share(db: Path, held: int, vehicle: str = VEHICLE) -> dict:
    """How many of the ``held`` held-out trips (as ``kerb validate`` splits them) drive at least
    one segment with pedestrians (``pedestrian_density`` > 0 at the trip's hour): the trips on
    which a strategy can reduce exposure at all. A check to run before the long validation."""
    from pipeline.db import connect
    from pipeline.validate import data as vdata

    con = connect(db, read_only=True)
    try:
        _, pieces = vdata.split_trips(con, vehicle, held)
        dens: dict[tuple[str, int], float] = {
            (s, int(h)): float(v) for s, h, v in con.execute(
                "SELECT segment_id, hour, persons FROM pedestrian_density WHERE persons > 0").fetchall()}
    finally:
        con.close()
    trips: dict[str, list] = {}
    for p in pieces:
        trips.setdefault(p.trip_id, []).append(p)
    with_peds = {t: sum(1 for p in ps for s in p.segments if dens.get((s, vdata.utc_hour(ps[0].t_start)), 0) > 0)
                 for t, ps in trips.items()}
    return {"held_out": len(trips), "with_pedestrians": sum(1 for n in with_peds.values() if n > 0),
            "median_segments_with_pedestrians": sorted(with_peds.values())[len(with_peds) // 2] if with_peds else 0}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m bench.validate_setup", description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=HEADLINE[0])
    ap.add_argument("--trips", type=int, default=HEADLINE[1])
    ap.add_argument("--days", type=int, default=HEADLINE[2])
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--check", type=int, metavar="HELD", default=None,
                    help="Also count the HELD held-out trips that pass pedestrians (see pedestrian_share).")
    a = ap.parse_args(argv)
    try:
        db, facts = build_history(a.seed, a.trips, a.days, workers=a.workers)
    except (ValueError, FileNotFoundError, RuntimeError) as e:
        sys.exit(f"python -m bench.validate_setup: {e}")
    if a.check:
        facts["pedestrians"] = pedestrian_share(db, a.check)
    print(json.dumps({"db": str(db), **facts}))


if __name__ == "__main__":
    main()
