"""CLI commands of the ingest stage (thin layer over pipeline.ingest)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from cli.apps import app, ingest_app  # noqa: F401
from cli.common import db_path, emit


def _parse_columns(spec: Optional[str]) -> Optional[dict]:
    if not spec:
        return None
    from pipeline.errors import KerbError

    out = {}
    for part in spec.split(","):
        if "=" not in part:
            raise KerbError(f"--columns {spec!r}: expected ROLE=NAME[,ROLE=NAME...] (roles time, lat, lon, "
                            "speed_kmh, speed_mps, vehicle)")
        k, v = part.split("=", 1)
        out[k.strip()] = v.strip()
    return out


def _run(stage, files: list[Path], **kw) -> None:
    """Open the database, run one ingest stage function on the files, print its result."""
    from pipeline.db import connect

    con = connect(db_path())
    try:
        result = stage(con, [str(f) for f in files], **kw)
    finally:
        con.close()
    emit(result, _human)


def _human(result: dict) -> None:
    for k, v in result.items():
        if k != "per_file":
            print(f"{k:36s} {v}")
    for f in result.get("per_file", []):
        state = "skipped (already ingested)" if f.get("skipped") else f"{f['rows_ok']} ok, {f['rows_bad']} quarantined"
        print(f"  {f['path']}: {state}")


@ingest_app.command("gps")
def ingest_gps_cmd(
    files: list[Path] = typer.Argument(..., help="GPS files: CSV, GPX, Parquet, SUMO FCD XML, VED CSV."),
    vehicle: Optional[str] = typer.Option(None, "--vehicle", help="Vehicle id (may be left out when the file names its vehicles)."),
    fmt: Optional[str] = typer.Option(None, "--format", help="Force the format: csv|gpx|parquet|fcd|ved."),
    columns: Optional[str] = typer.Option(None, "--columns", help="CSV/Parquet column mapping, e.g. time=ts,lat=Lat,lon=Lng."),
    t0: Optional[str] = typer.Option(None, "--t0", help="FCD: ISO time of simulation second 0 (default 2020-01-01T00:00:00Z)."),
    gap_s: float = typer.Option(300.0, "--gap-s", help="Time gap (s) that ends a trip."),
) -> None:
    """Ingest GPS traces: validated, bad rows quarantined, split into trips."""
    from pipeline.ingest.gps.stage import ingest_gps

    _run(ingest_gps, files, vehicle=vehicle, fmt=fmt, columns=_parse_columns(columns), t0=t0, gap_s=gap_s)


@ingest_app.command("can")
def ingest_can_cmd(
    files: list[Path] = typer.Argument(..., help="CAN logs: candump .log/.log.gz, .asc, .blf, .trc."),
    vehicle: str = typer.Option(..., "--vehicle", help="Vehicle id."),
    dbc: Path = typer.Option(..., "--dbc", help="DBC file for the bus."),
    signals: Optional[Path] = typer.Option(None, "--signals", help="Signal map TOML (which DBC signal is which quantity)."),
    gap_s: float = typer.Option(300.0, "--gap-s", help="Time gap (s) that ends a trip."),
) -> None:
    """Ingest CAN logs: decoded with the DBC, mapped signals on a 1 Hz grid in can_signals."""
    from pipeline.ingest.can.stage import ingest_can

    _run(ingest_can, files, vehicle=vehicle, dbc=dbc, signals=signals, gap_s=gap_s)


@ingest_app.command("obd")
def ingest_obd_cmd(
    files: list[Path] = typer.Argument(..., help="Polled OBD-II logs (CSV: time, header, pid, data|response)."),
    vehicle: str = typer.Option(..., "--vehicle", help="Vehicle id."),
    pids: Optional[Path] = typer.Option(None, "--pids", help="PID table CSV (e.g. the Prius Gen III table); default: standard mode 01 PIDs."),
    signals: Optional[Path] = typer.Option(None, "--signals", help="TOML with an [obd] table: quantity = \"HEADER:ShortName\"."),
    gap_s: float = typer.Option(300.0, "--gap-s", help="Time gap (s) that ends a trip."),
) -> None:
    """Ingest polled OBD-II logs decoded with a PID table (safe equation evaluator)."""
    from pipeline.ingest.obd.stage import ingest_obd

    _run(ingest_obd, files, vehicle=vehicle, pids=pids, signals=signals, gap_s=gap_s)


@ingest_app.command("density")
def ingest_density_cmd(
    file: Optional[Path] = typer.Argument(None, help="Footfall CSV, segment_id,hour,persons CSV, or SUMO edgeData XML (not with --from-osm)."),
    locations: Optional[Path] = typer.Option(None, "--locations", help="Counter locations CSV (footfall layout)."),
    fmt: Optional[str] = typer.Option(None, "--format", help="footfall | csv | edgedata (default: detected)."),
    sigma_m: float = typer.Option(150.0, "--sigma-m", help="Footfall: Gaussian distance-decay sigma (m)."),
    cutoff_m: float = typer.Option(450.0, "--cutoff-m", help="Footfall: no spreading beyond this distance (m)."),
    from_osm: bool = typer.Option(False, "--from-osm", help="No counts: the OpenStreetMap proxy (shops, stops, footways... near each segment)."),
    osm: Optional[Path] = typer.Option(None, "--osm", help="With --from-osm: OSM file to read places from (default: the one the network was built from)."),
    profile: Optional[Path] = typer.Option(None, "--profile", help="With --from-osm: day-profile JSON (default: the shipped Dublin fit)."),
) -> None:
    """Pedestrian counts (or the OSM proxy) into pedestrian_density (d_s per segment and hour)."""
    from pipeline.db import connect
    from pipeline.errors import KerbError

    if from_osm and file is not None:
        raise KerbError(f"give either FILE ({file}) or --from-osm, not both")
    if not from_osm and file is None:
        raise KerbError("missing FILE (a counts file), or use --from-osm for the OpenStreetMap proxy")
    if not from_osm and (osm or profile):
        raise KerbError("--osm and --profile only go with --from-osm")
    con = connect(db_path())
    try:
        if from_osm:
            from pipeline.ingest.density.osm import ingest_osm_density

            res = ingest_osm_density(con, osm, profile)
        else:
            from pipeline.ingest.density.stage import ingest_density

            res = ingest_density(con, file, locations=locations, fmt=fmt, sigma_m=sigma_m, cutoff_m=cutoff_m)
    finally:
        con.close()
    name = osm or ("OSM places" if from_osm else file)

    def human(r):
        if r["files_skipped_as_already_ingested"]:
            print(f"{name}: already ingested, skipped")
            return
        if r["format"] == "osm":
            print(f"{name} (OSM proxy): {r['rows_ok']} places, {r['segments_with_places']} of {r['segments']} "
                  f"segments near one; peak {r['peak_persons']} persons/h; profile {r['profile']}")
            return
        print(f"{name} ({r['format']}): {r['rows_ok']} readings, {r['rows_bad']} quarantined, "
              f"{r['segments']} segments with a density")
        for k in ("counters_without_location", "locations_without_counts", "counters_off_network", "unknown_edges"):
            if r.get(k):
                print(f"  {k.replace('_', ' ')}: {', '.join(map(str, r[k]))}")

    emit(res, human)
