"""``kerb simulate drives``: plan a driver, drive the history in SUMO, write sensor files and truth.

Output folder layout::

    gps/<vehicle>_<YYYY-MM-DD>.csv      GPS fixes (vehicle_id,t,lat,lon,speed_kmh), one file per day
    can/<vehicle>_<YYYY-MM-DD>.log      candump frames, one file per day
    kerb_phev.dbc, kerb_phev_signals.toml   the DBC the frames were encoded with, and its signal map
    truth/*.parquet                     ground truth (see :mod:`pipeline.simulate.truth`)
    pedestrians/edgedata.xml, density.csv   walkers per edge and hour (unless disabled)
    manifest.json                       parameters and counts (no wall-clock values: same seed,
                                        same bytes)
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import pandas as pd
import shapely

from pipeline.errors import KerbError
from pipeline.network.sumo_lookup import sumo_net_path
from pipeline.progress import step
from pipeline.simulate import can as canmod
from pipeline.simulate import gps as gpsmod
from pipeline.simulate.drive import QUIET_HIGHWAYS, drive_history
from pipeline.simulate.driver import chi_square, distance_m, edges_near, plan_driver
from pipeline.simulate.pedestrians import simulate_pedestrians
from pipeline.simulate.segmap import SegmentIndex
from pipeline.simulate.truth import observed_span, route_segments, segment_runs, write_parquet
from pipeline.sumo import Simulation, SumoOptions


@dataclass
class DriveConfig:
    """Parameters of ``kerb simulate drives`` (CLI options map 1:1)."""

    vehicle_id: str
    out_dir: Path
    routes: int = 4
    frequencies: list[float] | None = None
    trips: int = 200
    days: int = 60
    start_date: str = "2026-01-05"
    sampling_s: float = 1.0
    gps_sigma_m: float = 5.0
    seed: int = 0
    step_length: float = 1.0
    one_off_share: float = 0.05
    ev_trip_share: float = 0.35
    battery_kwh: float = 4.4
    route_length_m: tuple[float, float] = (1500.0, 5000.0)
    background_vph: float = 0.0
    pedestrians: bool = True
    persons_per_day: int = 3000
    ped_scale: float = 1.0
    ped_scale_csv: Path | None = None
    footfall: Path | None = None
    footfall_locations: Path | None = None
    artefacts: bool = True
    can_gzip: bool = False
    lookahead: bool = True
    home_near: tuple[float, float] | None = None
    home_radius_m: float = 1000.0
    dest_radius_m: float | None = None
    extra: dict = field(default_factory=dict)


def _validate(cfg: DriveConfig) -> None:
    if not cfg.vehicle_id or any(c in cfg.vehicle_id for c in ",/\\ \n"):
        raise KerbError(f"--vehicle {cfg.vehicle_id!r}: use a non-empty id without commas, slashes or spaces")
    if cfg.sampling_s <= 0 or cfg.step_length <= 0:
        raise KerbError(f"--sampling-s ({cfg.sampling_s}) and --step-length ({cfg.step_length}) must be > 0")
    if cfg.gps_sigma_m < 0:
        raise KerbError(f"--gps-sigma-m {cfg.gps_sigma_m}: must be >= 0")
    if cfg.routes < 1 or cfg.trips < 1:
        raise KerbError(f"--routes ({cfg.routes}) and --trips ({cfg.trips}) must be at least 1")
    if cfg.battery_kwh <= 0:
        raise KerbError(f"--battery-kwh {cfg.battery_kwh}: must be > 0")
    for p in (cfg.footfall, cfg.footfall_locations, cfg.ped_scale_csv):
        if p is not None and not Path(p).is_file():
            raise KerbError(f"{p}: file not found")
    _footfall(cfg)  # both or neither
    if cfg.home_near is None and cfg.dest_radius_m is not None:
        raise KerbError("--dest-radius-m needs --home-near (destinations are drawn around that point)")
    if cfg.home_near is not None:
        for name, r in (("--home-radius-m", cfg.home_radius_m), ("--dest-radius-m", cfg.dest_radius_m)):
            if r is not None and not r > 0:
                raise KerbError(f"{name} {r}: must be > 0")


def _placement(cfg: DriveConfig, candidates: list[str], edge_latlon) -> tuple[list | None, list | None, dict | None]:
    """Home and destination candidates of ``--home-near`` / ``--dest-radius-m`` (None: all edges)."""
    if cfg.home_near is None:
        return None, None, None
    pos = {e: edge_latlon(e) for e in candidates}
    homes = edges_near(pos, cfg.home_near, cfg.home_radius_m, "--home-near/--home-radius-m")
    dests = None
    if cfg.dest_radius_m is not None:
        dests = edges_near(pos, cfg.home_near, cfg.dest_radius_m, "--home-near/--dest-radius-m")
    info = {"home_near": list(cfg.home_near), "home_radius_m": cfg.home_radius_m, "home_candidates": len(homes),
            "dest_radius_m": cfg.dest_radius_m, "dest_candidates": len(dests) if dests else len(candidates)}
    return homes, dests, info


def _zone_fn(highway: dict[str, str] | None, index: SegmentIndex, net_types: dict[str, str]):
    """Segment -> in the driver's EV zone (quiet streets)."""
    if highway:
        return lambda s: highway.get(s) in QUIET_HIGHWAYS
    seg_edge = {s: e for e in index.edges() for s, _, _ in index.on_edge(e)}
    return lambda s: net_types.get(seg_edge.get(s, ""), "").replace("highway.", "") in QUIET_HIGHWAYS


def simulate_drives(cfg: DriveConfig, net_path: Path, index: SegmentIndex, highway: dict[str, str] | None = None,
                    segment_length: dict[str, float] | None = None, successors: dict | None = None,
                    geometry: dict | None = None) -> dict:
    """Run the whole simulator (see module docstring).

    Parameters
    ----------
    cfg : DriveConfig
    net_path : Path
        SUMO net.
    index : SegmentIndex
        Segment lookup for the net (from ``segment_sumo``, or pseudo-segments).
    highway : dict, optional
        segment_id -> OSM highway class (the EV zone); from the SUMO edge types when None.
    segment_length : dict, optional
        segment_id -> length (m), for energy per 100 m in the summary.
    successors : dict, optional
        segment_id -> set of next segment ids (``segment_successors``), to put back segments
        too short to hold a step (see :func:`pipeline.simulate.truth.segment_runs`).
    geometry : dict, optional
        segment_id -> shapely LineString (WGS84): which put-back chain the car drove.

    Returns
    -------
    dict
        Counts, route frequencies with χ², energy distribution, exhaust check, wall time.
    """
    _validate(cfg)
    wall0 = time.perf_counter()
    out = Path(cfg.out_dir)
    for sub in ("gps", "can", "truth"):
        d = out / sub
        if d.exists():
            shutil.rmtree(d)  # a rerun replaces the history, never mixes two
        d.mkdir(parents=True)
    shutil.copyfile(canmod.DBC_PATH, out / canmod.DBC_PATH.name)
    shutil.copyfile(canmod.SIGNALS_PATH, out / canmod.SIGNALS_PATH.name)
    db = canmod.load_dbc()
    rng = np.random.default_rng(cfg.seed)
    gmodel = gpsmod.GpsModel(sampling_s=cfg.sampling_s, sigma_m=cfg.gps_sigma_m)
    if not cfg.artefacts:
        gmodel.no_fix_trip_share = gmodel.outlier_rate = gmodel.duplicate_rate = gmodel.dropout_rate = 0.0
        gmodel.freeze_after_s = float("inf")

    # libsumo: loaded only where a simulation runs (one per process)
    import libsumo as t

    per_day: dict[str, dict[str, list] | None] = {}  # day -> pending fixes/frames (None once written)
    n_fixes = n_frames = 0
    seg_tables, step_tables, trip_rows, artefacts = [], [], [], []
    with Simulation(net_path, SumoOptions(step_length=cfg.step_length, seed=cfg.seed)) as sim:
        lengths = {}

        def edge_len(e: str) -> float:
            if e not in lengths:
                lengths[e] = t.lane.getLength(f"{e}_0")
            return lengths[e]

        def drivable(e: str) -> bool:
            for i in range(t.edge.getLaneNumber(e)):  # lane 0 is often the sidewalk
                allowed = t.lane.getAllowed(f"{e}_{i}")  # empty = every class may use it
                if not allowed or "passenger" in allowed:
                    return True
            return False

        known = set(t.edge.getIDList())
        candidates = sorted(e for e in index.edges()
                            if e in known and not e.startswith(":") and edge_len(e) >= 20.0 and drivable(e))
        if len(candidates) < 10:
            raise KerbError(f"{net_path}: only {len(candidates)} drivable SUMO edges carry segments")
        net_types = {e: t.edge.getType(e) for e in candidates} if not highway else {}
        zone = _zone_fn(highway, index, net_types)

        def edge_latlon(e: str) -> tuple[float, float]:
            shape = t.lane.getShape(f"{e}_0")
            x, y = shape[len(shape) // 2]  # a vertex near the middle: edges here are short
            lon, lat = t.simulation.convertGeo(x, y)
            return lat, lon

        homes, dests, placement = _placement(cfg, candidates, edge_latlon)
        step("planning the driver (home, habitual routes, calendar)")
        plan = plan_driver(cfg.vehicle_id, sim.find_route, edge_len, candidates, seed=cfg.seed,
                           n_routes=cfg.routes, frequencies=cfg.frequencies, n_trips=cfg.trips, days=cfg.days,
                           start_date=cfg.start_date, one_off_share=cfg.one_off_share,
                           ev_trip_share=cfg.ev_trip_share, len_range_m=cfg.route_length_m,
                           home_candidates=homes, dest_candidates=dests, placement=placement)
        if placement:  # where the home landed, for the manifest (rounded: same seed, same bytes)
            lat, lon = edge_latlon(plan.home_edge)
            plan.params["placement"].update(home_latlon=[round(lat, 6), round(lon, 6)],
                                            home_distance_m=round(distance_m(cfg.home_near, (lat, lon)), 1))
        for d in drive_history(sim, plan, index, zone, capacity_kwh=cfg.battery_kwh,
                               background_vph=cfg.background_vph, candidates=candidates, seed=cfg.seed,
                               lookahead=cfg.lookahead):
            tr = d.trip
            day = datetime.fromtimestamp(d.depart_unix, timezone.utc).strftime("%Y-%m-%d")
            if day not in per_day:  # trips come in time order: the previous day is complete
                for prev in [k for k, b in per_day.items() if b is not None]:
                    counts = _flush_day(out, cfg.vehicle_id, prev, per_day[prev], artefacts, cfg.can_gzip)
                    n_fixes, n_frames = n_fixes + counts[0], n_frames + counts[1]
                    per_day[prev] = None
                per_day[day] = {"fixes": [], "frames": []}
            bucket = per_day[day]
            fixes, dropouts = gpsmod.sample_trip(d.steps, gmodel, rng)
            fixes.insert(0, "trip_id", tr.trip_id)
            bucket["fixes"].append(fixes)
            frames = canmod.trip_frames(d.steps, cfg.step_length, rng, db)
            bucket["frames"].extend(frames)
            runs = segment_runs(d.steps, d.modes, cfg.step_length, successors, segment_length, geometry,
                                observed_span(fixes))
            seg_tables.append(runs)
            step_tables.append(d.steps)
            for dr in dropouts:
                artefacts.append({"trip_id": tr.trip_id, "gps_file": f"gps/{cfg.vehicle_id}_{day}.csv",
                                  "row_number": None, "t": dr["t_from"], "kind": "dropout",
                                  "n_missing": dr["n_missing"]})
            st = d.steps
            trip_rows.append({
                "trip_id": tr.trip_id, "vehicle_id": cfg.vehicle_id, "route_k": tr.route_k,
                "kind": "habitual" if tr.route_k else "one-off", "planned_depart": tr.depart_unix,
                "t_start": float(st["t"].iloc[0] - cfg.step_length) if len(st) else d.depart_unix,
                "t_end": float(st["t"].iloc[-1]) if len(st) else d.depart_unix,
                "ev_trip": tr.ev_trip, "charged_before": tr.charged_before,
                "soc_end": float(st["soc"].iloc[-1]) if len(st) else None,
                "elec_kwh": float(st["elec_wh"].sum() / 1000), "co2_g": float(st["co2_mg"].sum() / 1000),
                "fuel_g": float(st["fuel_mg"].sum() / 1000), "dist_m": float((st["speed_ms"] * cfg.step_length).sum()),
                "n_steps": len(st), "n_segments": len(runs), "n_fixes": len(fixes), "n_frames": len(frames),
                "arrived": d.arrived, "teleported": d.teleported,
                "gps_file": f"gps/{cfg.vehicle_id}_{day}.csv",
                "can_file": f"can/{cfg.vehicle_id}_{day}.log" + (".gz" if cfg.can_gzip else ""),
                "origin_edge": tr.edges[0], "destination_edge": tr.edges[-1],
            })

    step("writing the last day's files and the truth")
    for prev in [k for k, b in per_day.items() if b is not None]:
        counts = _flush_day(out, cfg.vehicle_id, prev, per_day[prev], artefacts, cfg.can_gzip)
        n_fixes, n_frames = n_fixes + counts[0], n_frames + counts[1]

    segs = pd.concat(seg_tables, ignore_index=True)
    if segment_length:
        segs["length_m"] = segs["segment_id"].map(segment_length)
    steps_all = pd.concat(step_tables, ignore_index=True)
    steps_all["t"] = pd.to_datetime(np.round(steps_all["t"].to_numpy() * 1e6).astype("int64"), unit="us", utc=True)
    trips = pd.DataFrame(trip_rows)
    for c in ("planned_depart", "t_start", "t_end"):
        trips[c] = pd.to_datetime(np.round(trips[c].to_numpy(dtype=float) * 1e6).astype("int64"), unit="us", utc=True)
    art = pd.DataFrame(artefacts, columns=["trip_id", "gps_file", "row_number", "t", "kind", "n_missing"])
    art["expect_quarantine"] = art["kind"].isin(list(gpsmod.QUARANTINED_KINDS))
    art["reason_prefix"] = art["kind"].map(gpsmod.QUARANTINED_KINDS)
    art = art.sort_values(["gps_file", "t", "kind"], kind="stable").reset_index(drop=True)
    art["t"] = pd.to_datetime(np.round(art["t"].to_numpy(dtype=float) * 1e6).astype("int64"), unit="us", utc=True)
    art["row_number"] = art["row_number"].astype("Int64")
    routes = pd.DataFrame([{"route_k": r.route_k, "frequency": r.frequency, "length_m": r.length_m,
                            "edges": list(r.edges), "segments": route_segments(r.edges, index)} for r in plan.routes])
    write_parquet(segs, out / "truth" / "segments.parquet")
    write_parquet(trips, out / "truth" / "trips.parquet")
    write_parquet(routes, out / "truth" / "routes.parquet")
    write_parquet(art, out / "truth" / "gps_artefacts.parquet")
    write_parquet(steps_all, out / "truth" / "steps.parquet")

    ped = None
    if cfg.pedestrians:
        step(f"walking {cfg.persons_per_day} pedestrians for a day")
        ped = simulate_pedestrians(net_path, out / "pedestrians", persons_per_day=cfg.persons_per_day, seed=cfg.seed,
                                   scale=_ped_scale(cfg), footfall=_footfall(cfg))
        ped = {k: (str(Path(v).relative_to(out)) if k in ("edgedata", "density_csv") else v) for k, v in ped.items()}

    summary = summarise(segs, trips, plan, art)
    summary.update({"vehicle_id": cfg.vehicle_id, "trips": len(trips), "gps_fixes": n_fixes, "can_frames": n_frames,
                    "gps_files": len(per_day), "can_files": len(per_day), "pedestrians": ped,
                    "home_edge": plan.home_edge})
    if placement:
        summary["placement"] = plan.params["placement"]
    manifest = {"config": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(cfg).items() if k != "out_dir"},
                "driver": plan.params, "summary": summary,
                "files": {"dbc": canmod.DBC_PATH.name, "signals": canmod.SIGNALS_PATH.name}}
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2, sort_keys=True, default=str) + "\n")
    summary["out_dir"] = str(out)
    summary["wall_s"] = round(time.perf_counter() - wall0, 2)
    return summary


def _ped_scale(cfg: DriveConfig) -> float | dict[str, float]:
    """Factor(s) from simulated walkers to real counts: ``--ped-scale`` times, per edge, the
    factors of ``--ped-scale-csv`` (``sumo_edge_id,factor``)."""
    if cfg.ped_scale < 0:
        raise KerbError(f"--ped-scale {cfg.ped_scale}: must be >= 0")
    if cfg.ped_scale_csv is None:
        return cfg.ped_scale
    path = Path(cfg.ped_scale_csv)
    try:
        df = pd.read_csv(path, dtype={"sumo_edge_id": str})
    except (OSError, ValueError) as e:
        raise KerbError(f"{path}: cannot read scale file: {e}") from None
    if list(df.columns[:2]) != ["sumo_edge_id", "factor"]:
        raise KerbError(f"{path}: expected columns sumo_edge_id,factor, found {list(df.columns)}")
    f = pd.to_numeric(df["factor"], errors="coerce")
    bad = f.isna() | (f < 0)
    if bad.any():
        i = int(np.flatnonzero(bad.to_numpy())[0])
        raise KerbError(f"{path}: row {i + 2}: factor {df['factor'].iat[i]!r} is not a non-negative number")
    return {e: cfg.ped_scale * float(x) for e, x in zip(df["sumo_edge_id"], f)}


def _footfall(cfg: DriveConfig) -> tuple[Path, Path] | None:
    if (cfg.footfall is None) != (cfg.footfall_locations is None):
        raise KerbError("--footfall and --footfall-locations go together (counts and counter positions)")
    return None if cfg.footfall is None else (Path(cfg.footfall), Path(cfg.footfall_locations))


def _flush_day(out: Path, vehicle_id: str, day: str, bucket: dict, artefacts: list,
               gz: bool = False) -> tuple[int, int]:
    """Write one day's GPS CSV and candump log; record the file lines of GPS artefacts."""
    fixes = pd.concat(bucket["fixes"], ignore_index=True)
    gpath = out / "gps" / f"{vehicle_id}_{day}.csv"
    lines = np.asarray(gpsmod.write_csv(gpath, vehicle_id, fixes))
    bad = fixes["artefact"].to_numpy() != ""
    for ln, tid, t, kind in zip(lines[bad], fixes["trip_id"][bad], fixes["t"][bad], fixes["artefact"][bad]):
        artefacts.append({"trip_id": tid, "gps_file": f"gps/{gpath.name}", "row_number": int(ln),
                          "t": float(t), "kind": kind, "n_missing": 0})
    suffix = ".log.gz" if gz else ".log"
    n_frames = canmod.write_candump(out / "can" / f"{vehicle_id}_{day}{suffix}", sorted(bucket["frames"]))
    return len(fixes), n_frames


def summarise(segs: pd.DataFrame, trips: pd.DataFrame, plan, art: pd.DataFrame) -> dict:
    """Figures of a history: route counts vs configured (χ²), EV energy per 100 m, exhaust on EV."""
    counts = [int((trips["route_k"] == r.route_k).sum()) for r in plan.routes]
    chi = chi_square(counts, [r.frequency for r in plan.routes])
    ev = segs[(segs["mode"] == "ev") & segs["segment_id"].notna()]
    # whole traversals only: the first and last segment of a trip are partly driven
    last = segs.groupby("trip_id")["seq"].transform("max")
    inner = ev[(ev["seq"] > 0) & (ev["seq"] < last.loc[ev.index])]
    e_per_100 = None
    if "length_m" in segs and len(inner):
        x = inner["ev_kwh"] / inner["length_m"] * 100.0
        e_per_100 = {"median": float(x.median()), "p95": float(x.quantile(0.95)), "max": float(x.max()),
                     "min": float(x.min()), "share_in_0_0.05": float(((x >= 0) & (x <= 0.05)).mean())}
    per_seg = inner.groupby("segment_id")["ev_kwh"].mean()
    return {
        "route_counts": {str(r.route_k): c for r, c in zip(plan.routes, counts)},
        "route_expected": {str(r.route_k): round(e, 2) for r, e in zip(plan.routes, chi["expected"])},
        "one_off_trips": int((trips["route_k"] == 0).sum()),
        "chi2": chi["chi2"], "chi2_dof": chi["dof"], "chi2_p": chi["p_value"],
        "ev_traversals": int(len(ev)), "ice_traversals": int((segs["mode"] == "ice").sum()),
        "ev_kwh_per_traversal": {"median": float(per_seg.median()) if len(per_seg) else None,
                                 "p95": float(per_seg.quantile(0.95)) if len(per_seg) else None},
        "ev_kwh_per_100m": e_per_100,
        "co2_mg_on_ev_segments": float(ev["co2_mg"].sum()),
        "nox_mg_on_ev_segments": float(ev["nox_mg"].sum()),
        "pmx_mg_on_ev_segments": float(ev["pmx_mg"].sum()),
        "unmapped_steps_share": float(segs.loc[segs["segment_id"].isna(), "n_steps"].sum() / max(1, segs["n_steps"].sum())),
        "gps_artefacts": {k: int(v) for k, v in art["kind"].value_counts().sort_index().items()},
        "gps_rows_to_quarantine": int(art["expect_quarantine"].sum()),
        "trips_not_arrived": int((~trips["arrived"]).sum()), "trips_teleported": int(trips["teleported"].sum()),
    }


def simulate_from_db(con, cfg: DriveConfig) -> dict:
    """:func:`simulate_drives` on the network built in the database (``kerb network build``)."""
    net = sumo_net_path(con)
    index = SegmentIndex.from_db(con)
    if not index.edges():
        raise KerbError("segment_sumo is empty: the network has no SUMO mapping (rebuild without --no-sumo)")
    rows = con.execute("SELECT segment_id, highway, length_m, geometry FROM segments").fetchall()
    highway = {s: h for s, h, _, _ in rows}
    length = {s: float(l) for s, _, l, _ in rows}
    geometry = dict(zip([r[0] for r in rows], shapely.from_wkb([bytes(r[3]) for r in rows])))
    succ: dict[str, set[str]] = {}
    for a, b in con.execute("SELECT segment_id, next_segment_id FROM segment_successors").fetchall():
        succ.setdefault(a, set()).add(b)
    return simulate_drives(cfg, net, index, highway, length, succ, geometry)
