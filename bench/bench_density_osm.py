"""The OSM pedestrian-density proxy on Dublin, against the real hourly footfall counters.

Needs ``../shared/data/dublin`` (skips with a reason otherwise). Figures (also in
``bench/out/bench_density_osm.json``; the fitted profile in ``bench/out/osm_density_profile.json``,
``python -m bench.bench_density_osm --write-profile`` also installs it as
``data/osm_density_profile.json``, the profile ``kerb ingest density --from-osm`` ships with):

* Spearman rank correlation of proxy vs counts on counter segments × hours of day: in sample
  (fitted on every counter) and held out (each counter predicted by a fit on the others,
  5 folds), the day shape alone as baseline, and between counters (daily totals);
* planning level: a simulated Dublin vehicle (``kerb simulate drives`` on the Dublin network,
  ingested, matched and mined with the ordinary commands), Problem 1 from its home at every
  hour 7-20 with the paper's 0.22 kWh, planned on the proxy and on the counters, both scored
  on the counters (:func:`pipeline.validate.proxy.plan_exposure`). The counters know
  d_s only within 450 m of a counter; "unmasked" lets the proxy plan everywhere (EV spent
  where the counters know nothing scores nothing), "masked" plans on the proxy only where the
  counters give a value (does the proxy rank those segments as the counters do?).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
OUT = HERE / "out"
DUBLIN = REPO.parent / "shared" / "data" / "dublin"
HOURS = range(7, 21)


def _kerb(db: Path, *args: str) -> None:
    cp = subprocess.run([sys.executable, "-m", "cli.main", "--db", str(db), "--json", *args], cwd=REPO,
                        capture_output=True, text=True, env=dict(os.environ, KERB_PROGRESS="0"))
    if cp.returncode != 0:
        raise RuntimeError(f"kerb {' '.join(args[:2])}: {cp.stderr.strip()[-400:]}")


def prepare(work: Path) -> Path:
    """The Dublin network, a simulated vehicle's mined history and the counters, in one database."""
    db = work / "dublin.duckdb"
    if (work / "ready").exists():
        return db
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    sim = work / "sim"
    _kerb(db, "network", "build", str(DUBLIN / "dublin.osm.pbf"))
    _kerb(db, "simulate", "drives", "--vehicle", "dub1", "--out", str(sim), "--trips", "60", "--days", "20",
          "--no-pedestrians", "--no-artefacts", "--seed", "1")
    _kerb(db, "ingest", "gps", *map(str, sorted((sim / "gps").glob("*.csv"))), "--vehicle", "dub1")
    _kerb(db, "ingest", "can", *map(str, sorted((sim / "can").glob("*.log"))), "--vehicle", "dub1",
          "--dbc", str(sim / "kerb_phev.dbc"), "--signals", str(sim / "kerb_phev_signals.toml"))
    _kerb(db, "match", "--vehicle", "dub1", "--workers", "1")
    _kerb(db, "mine", "--vehicle", "dub1")
    _kerb(db, "ingest", "density", str(DUBLIN / "footfall_2023_hourly.csv"),
          "--locations", str(DUBLIN / "footfall_counter_locations.csv"))
    (work / "ready").touch()
    return db


def _as_dict(long) -> dict:
    out: dict = {}
    for s, h, v in long.itertuples(index=False):
        out.setdefault(s, np.zeros(24))[int(h)] = float(v)
    return out


def run(write_profile: bool = False) -> dict:
    from pipeline.db import connect
    from pipeline.ingest.density import osm as dosm
    from pipeline.ingest.density import osm_fit as fit
    from pipeline.validate import data as vdata
    from pipeline.validate.proxy import plan_exposure

    OUT.mkdir(exist_ok=True)
    t0 = time.perf_counter()
    db = prepare(OUT / "density_osm.work")
    t_prep = time.perf_counter() - t0
    con = connect(db, read_only=True)
    t0 = time.perf_counter()
    places = dosm.read_places(DUBLIN / "dublin.osm.pbf")
    feats = dosm.place_features(con, places)
    t_feat = time.perf_counter() - t0
    cd = fit.counter_data(con, DUBLIN / "footfall_2023_hourly.csv", DUBLIN / "footfall_counter_locations.csv",
                          feats, max_distance_m=100.0)
    ev = fit.evaluate(cd)
    prof = ev.pop("profile")
    facts = {k: (round(v, 3) if isinstance(v, float) else v) for k, v in ev.items()}
    facts["summary"] = (f"fitted on {facts['counters']} Dublin counters (2023 hourly means); held-out Spearman "
                        f"{facts['spearman_cells_held_out']} on counter segments x hours")
    prof.to_json(OUT / "osm_density_profile.json", facts)
    if write_profile:
        shutil.copy(OUT / "osm_density_profile.json", dosm.PROFILE_FILE)
    # planning level
    train, _ = vdata.split_trips(con, "dub1", 1)
    pdata = vdata.plan_data(con, "dub1", train)
    counters = pdata.density
    proxy = _as_dict(prof.density(feats))
    masked = {s: v for s, v in proxy.items() if s in counters}
    uniform = {s: np.ones(24) for s in counters}
    keep = ("cells", "origins", "reduction_plan_on_counters", "reduction_plan_on_proxy", "share_of_counter_plan_reduction")
    planning = {}
    for name, d in (("proxy_unmasked", proxy), ("proxy_masked", masked), ("uniform_masked", uniform)):
        r = plan_exposure(pdata, d, counters, 0.22, HOURS)
        planning[name] = {k: (round(r[k], 3) if isinstance(r.get(k), float) else r.get(k)) for k in keep}
    route_segs = {s for _, segs, _ in pdata.routes for s in segs}
    # Segment level: the proxy against the counters' kernel-spread density (the planner's d_s
    # from counters) on every segment the counters reach, and on the vehicle's route segments.
    from scipy.stats import spearmanr

    def seg_rho(segs):
        segs = sorted(s for s in segs if s in counters and s in proxy)
        a = np.concatenate([proxy[s] for s in segs]) if segs else np.zeros(0)
        b = np.concatenate([counters[s] for s in segs]) if segs else np.zeros(0)
        return round(float(spearmanr(a, b).statistic), 3) if len(segs) > 2 else None

    segment_level = {"all_counter_segments_x_hours": seg_rho(counters), "segments": len(counters),
                     "route_counter_segments_x_hours": seg_rho(route_segs)}
    out = {"places": {k: int((places["kind"] == k).sum()) for k in dosm.KINDS}, "segments": len(feats),
           "correlation": facts, "planning": planning, "segment_level": segment_level, "routes": len(pdata.routes),
           "route_segments": len(route_segs), "route_segments_with_counter_density": len(route_segs & set(counters)),
           "budget_kwh": 0.22, "hours": f"{HOURS.start}-{HOURS.stop - 1}",
           "seconds": {"prepare": round(t_prep, 1), "places_and_features": round(t_feat, 1)}}
    (OUT / "bench_density_osm.json").write_text(json.dumps(out, indent=1) + "\n")
    return out


def main(argv: list[str] | None = None) -> None:
    if not DUBLIN.is_dir():
        print(f"bench_density_osm: skipped ({DUBLIN} not present)")
        return
    out = run(write_profile="--write-profile" in (argv or []))
    c, p = out["correlation"], out["planning"]
    print(f"places read from dublin.osm.pbf: {out['places']}")
    print(f"counters on the network: {c['counters']} ({c['cells']} counter x hour cells)")
    print(f"Spearman counter segments x hours: in sample {c['spearman_cells_in_sample']}, held out "
          f"{c['spearman_cells_held_out']} (day shape alone, held out: {c['spearman_cells_day_shape_only_held_out']})")
    print(f"Spearman between counters (daily totals): in sample {c['spearman_counters_in_sample']}, held out "
          f"{c['spearman_counters_held_out']}; within a counter over its hours (median, held out) "
          f"{c['spearman_within_counter_hours_held_out']}")
    sl = out["segment_level"]
    print(f"Spearman vs the counters' kernel-spread d_s, segments x hours: all {sl['segments']} segments the counters "
          f"reach {sl['all_counter_segments_x_hours']}, the vehicle's route segments {sl['route_counter_segments_x_hours']}")
    print(f"planning (vehicle dub1, {out['routes']} routes, {out['route_segments_with_counter_density']} of "
          f"{out['route_segments']} route segments have a counter density, {out['budget_kwh']} kWh, hours {out['hours']}):")
    for k, r in p.items():
        print(f"  plan on {k:15s} scored on counters: exposure reduction vs None-Opt {100 * r['reduction_plan_on_proxy']:.1f} % "
              f"(planning on the counters: {100 * r['reduction_plan_on_counters']:.1f} %; share "
              f"{100 * r['share_of_counter_plan_reduction']:.0f} %)")
    print(f"seconds: {out['seconds']}")


if __name__ == "__main__":
    main(sys.argv[1:])
