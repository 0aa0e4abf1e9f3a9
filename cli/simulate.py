"""CLI commands of the simulate stage (thin layer over pipeline.simulate)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from cli.apps import app, simulate_app  # noqa: F401
from cli.common import db_path, emit


def _floats(spec: Optional[str], name: str, n: int | None = None) -> Optional[list[float]]:
    if not spec:
        return None
    from pipeline.errors import KerbError

    try:
        vals = [float(x) for x in spec.split(",")]
    except ValueError:
        raise KerbError(f"{name} {spec!r}: expected comma-separated numbers") from None
    if n is not None and len(vals) != n:
        raise KerbError(f"{name} {spec!r}: expected {n} numbers")
    return vals


def _human(r: dict) -> None:
    print(f"simulated {r['trips']} trips of {r['vehicle_id']} -> {r['out_dir']}  ({r['wall_s']:.1f} s)")
    print(f"  GPS fixes {r['gps_fixes']:,} in {r['gps_files']} files, CAN frames {r['can_frames']:,}")
    exp = r["route_expected"]
    print("  route counts (expected): " + ", ".join(f"R{k} {v} ({exp[k]})" for k, v in r["route_counts"].items())
          + f", one-off {r['one_off_trips']}; chi2 {r['chi2']:.2f} (dof {r['chi2_dof']}, p {r['chi2_p']:.3f})")
    e = r.get("ev_kwh_per_100m")
    if e:
        print(f"  EV energy per 100 m: median {e['median']:.4f} kWh, p95 {e['p95']:.4f} kWh")
    print(f"  exhaust on EV segments: CO2 {r['co2_mg_on_ev_segments']:g} mg, NOx {r['nox_mg_on_ev_segments']:g} mg")
    print(f"  GPS artefacts {r['gps_artefacts']} ({r['gps_rows_to_quarantine']} rows for ingest to quarantine)")
    pl = r.get("placement")
    if pl:
        print(f"  home {pl['home_distance_m']:.0f} m from {pl['home_near'][0]},{pl['home_near'][1]} "
              f"({pl['home_candidates']} home edges within {pl['home_radius_m']:.0f} m, "
              f"{pl['dest_candidates']} destination edges)")
    if r.get("pedestrians"):
        print(f"  pedestrians: {r['pedestrians']['persons']} walkers, {r['pedestrians']['edgedata']}")


@simulate_app.command("drives")
def drives(
    vehicle: str = typer.Option(..., "--vehicle", help="Vehicle id written into the GPS files."),
    out: Path = typer.Option(..., "--out", help="Output folder (gps/, can/, truth/, pedestrians/)."),
    routes: int = typer.Option(4, "--routes", help="Number of habitual routes from home."),
    frequencies: Optional[str] = typer.Option(None, "--frequencies", help="Route shares, e.g. 0.4,0.3,0.2,0.1 (default: the paper's)."),
    trips: int = typer.Option(200, "--trips", help="Number of trips."),
    days: int = typer.Option(60, "--days", help="Days the history spans."),
    start_date: str = typer.Option("2026-01-05", "--start-date", help="First day (YYYY-MM-DD, UTC)."),
    sampling_s: float = typer.Option(1.0, "--sampling-s", help="GPS sampling interval (s)."),
    gps_sigma_m: float = typer.Option(5.0, "--gps-sigma-m", help="GPS position error, standard deviation per axis (m)."),
    seed: int = typer.Option(0, "--seed", help="Random seed: same seed, identical files."),
    step_length: float = typer.Option(1.0, "--step-length", help="SUMO step length (s)."),
    one_off_share: float = typer.Option(0.05, "--one-off-share", help="Share of one-off trips (not a habitual route)."),
    ev_trip_share: float = typer.Option(0.35, "--ev-trip-share", help="Share of trips driven electric wherever the battery allows."),
    battery_kwh: float = typer.Option(4.4, "--battery-kwh", help="Usable HV battery (2015 Prius Plug-in: 4.4 kWh)."),
    route_length: str = typer.Option("1500,5000", "--route-length", help="Accepted habitual route length range MIN,MAX (m)."),
    background_vph: float = typer.Option(0.0, "--background-vph", help="Random background cars inserted per hour."),
    pedestrians: bool = typer.Option(True, "--pedestrians/--no-pedestrians", help="Also walk pedestrians and write edgeData."),
    persons_per_day: int = typer.Option(3000, "--persons-per-day", help="Walkers simulated for the pedestrian day."),
    ped_scale: float = typer.Option(1.0, "--ped-scale", help="Factor from simulated walkers to real counts (all edges)."),
    ped_scale_csv: Optional[Path] = typer.Option(None, "--ped-scale-csv", help="Per-edge factors: CSV sumo_edge_id,factor (times --ped-scale)."),
    footfall: Optional[Path] = typer.Option(None, "--footfall", help="Real hourly counter file (Dublin footfall layout) to scale walkers to."),
    footfall_locations: Optional[Path] = typer.Option(None, "--footfall-locations", help="Counter positions for --footfall (name,lat,lon CSV)."),
    artefacts: bool = typer.Option(True, "--artefacts/--no-artefacts", help="Inject GPS artefacts (no-fix, outliers, duplicates, dropouts, frozen)."),
    can_gzip: bool = typer.Option(False, "--can-gzip", help="Write the candump logs gzip-compressed (.log.gz, ~4x smaller)."),
    lookahead: bool = typer.Option(True, "--lookahead/--no-lookahead", hidden=True,
                                   help="Ablation: --no-lookahead switches the class only on the segment (leaks exhaust)."),
    home_near: Optional[str] = typer.Option(None, "--home-near", help="Put the driver near LAT,LON (WGS84): the home edge is drawn among edges within --home-radius-m of it."),
    home_radius_m: float = typer.Option(1000.0, "--home-radius-m", help="Radius (m) around --home-near the home edge lies in."),
    dest_radius_m: Optional[float] = typer.Option(None, "--dest-radius-m", help="Also draw destinations among edges within this radius (m) of --home-near."),
    sumo_net: Optional[Path] = typer.Option(None, "--sumo-net", help="Drive on a bare SUMO net (pseudo-segments) instead of the built network."),
) -> None:
    """Simulate a PHEV driver's history in SUMO: GPS, CAN (candump + DBC) and ground truth."""
    from pipeline.simulate.stage import DriveConfig

    lo_hi = _floats(route_length, "--route-length", 2)
    near = _floats(home_near, "--home-near", 2)
    cfg = DriveConfig(vehicle_id=vehicle, out_dir=out, routes=routes,
                      frequencies=_floats(frequencies, "--frequencies", routes), trips=trips, days=days,
                      start_date=start_date, sampling_s=sampling_s, gps_sigma_m=gps_sigma_m, seed=seed,
                      step_length=step_length, one_off_share=one_off_share, ev_trip_share=ev_trip_share,
                      battery_kwh=battery_kwh, route_length_m=(lo_hi[0], lo_hi[1]), background_vph=background_vph,
                      pedestrians=pedestrians, persons_per_day=persons_per_day, ped_scale=ped_scale,
                      ped_scale_csv=ped_scale_csv, footfall=footfall, footfall_locations=footfall_locations,
                      artefacts=artefacts, can_gzip=can_gzip,
                      lookahead=lookahead, home_near=(near[0], near[1]) if near else None,
                      home_radius_m=home_radius_m, dest_radius_m=dest_radius_m)
    if sumo_net is not None:
        from pipeline.simulate.stage import simulate_drives
        from pipeline.simulate.segmap import SegmentIndex

        result = simulate_drives(cfg, sumo_net, SegmentIndex.from_sumo_net(sumo_net))
    else:
        from pipeline.db import connect
        from pipeline.simulate.stage import simulate_from_db

        con = connect(db_path(), read_only=True)
        try:
            result = simulate_from_db(con, cfg)
        finally:
            con.close()
    emit(result, _human)
