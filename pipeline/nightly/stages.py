"""The stage functions the nightly batch calls, each imported directly and called with explicit arguments.

Each stage is owned by its own package (``pipeline.network``, ``pipeline.ingest.gps`` ...);
this module only maps ``kerb.toml``'s options onto their keyword arguments and makes each
result small for the batch summary. A stage that is renamed, or an option it no longer has,
fails here at import or call time (ImportError / TypeError), never silently.
"""

from __future__ import annotations

from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from pipeline.db import artefact_dir
from pipeline.export.stage import export_vehicle
from pipeline.ingest.can.batch import ingest_can_batch as _ingest_can_batch
from pipeline.ingest.can.stage import ingest_can
from pipeline.ingest.density.osm import ingest_osm_density
from pipeline.ingest.density.stage import ingest_density as _ingest_density
from pipeline.ingest.gps.batch import ingest_gps_batch as _ingest_gps_batch
from pipeline.ingest.gps.stage import ingest_gps
from pipeline.ingest.obd.stage import ingest_obd
from pipeline.keys import key_id, load_private_key
from pipeline.match.stage import match_trips
from pipeline.mine.stage import mine as _mine
from pipeline.network import build_network as _build_network
from pipeline.plan.stage import plan as _plan
from pipeline.validate.stage import validate as _validate
from pipeline.vehicle import ScheduleFileError, VehicleSchedule


def _jsonable(out: Any, depth: int = 0) -> Any:
    """A stage's result made small for the batch summary: scalars, short lists, two levels of dicts."""
    if isinstance(out, dict):
        if depth >= 2:
            return f"{len(out)} entries"
        return {k: _jsonable(v, depth + 1) for k, v in out.items() if k != "per_file"}
    if isinstance(out, (list, tuple)):
        return [_jsonable(v, depth + 1) for v in out] if len(out) <= 5 else f"{len(out)} items"
    return out if isinstance(out, (str, int, float, bool, type(None))) else str(out)


# -- network ---------------------------------------------------------------------------------
def build_network(con, cfg, db_path: Path) -> dict:
    """Build segments, successors and the SUMO net from ``cfg.osm``."""
    return _jsonable(_build_network(con, cfg.osm, max_segment_m=cfg.max_segment_m, sumo_dir=artefact_dir(db_path),
                                    build_sumo=cfg.build_sumo))


# -- ingest ----------------------------------------------------------------------------------
def ingest(con, kind: str, files: list[Path], inbox) -> dict:
    """Ingest new files of one kind (``gps``, ``can``, ``obd``) for one vehicle inbox, file by file."""
    paths = [str(f) for f in files]
    if kind == "gps":
        out = ingest_gps(con, paths, vehicle=inbox.vehicle_id)
    elif kind == "can":
        out = ingest_can(con, paths, vehicle=inbox.vehicle_id, dbc=inbox.dbc, signals=inbox.signals)
    elif kind == "obd":
        out = ingest_obd(con, paths, vehicle=inbox.vehicle_id, pids=inbox.pids, signals=inbox.signals)
    else:
        raise ValueError(f"unknown ingest kind {kind!r} (gps, can, obd)")
    return _jsonable(out)


def ingest_can_batch(con, files: list[Path], inbox, workers: int, scheduler: str | None,
                     decoded: dict | None = None, shas: dict | None = None) -> dict:
    """Ingest a vehicle's new CAN logs together (decoded in parallel, few transactions)."""
    out = _ingest_can_batch(con, [str(f) for f in files], vehicle=inbox.vehicle_id, dbc=inbox.dbc,
                            signals=inbox.signals, workers=workers, scheduler=scheduler, decoded=decoded, shas=shas)
    return dict(_jsonable(out), errors=list(out.get("errors", [])))


def ingest_gps_batch(con, files: list[Path], inbox, workers: int, scheduler: str | None,
                     parsed: dict | None = None, shas: dict | None = None) -> dict:
    """Ingest a vehicle's new GPS files together (parsed in parallel, one transaction)."""
    out = _ingest_gps_batch(con, [str(f) for f in files], vehicle=inbox.vehicle_id, workers=workers,
                            scheduler=scheduler, parsed=parsed, shas=shas)
    return dict(_jsonable(out), errors=list(out.get("errors", [])))


def ingest_density(con, path: Path, locations: Path | None, osm: bool = False) -> dict:
    """Ingest one pedestrian-density file (``osm``: the OpenStreetMap proxy from that OSM file)."""
    if osm:
        return _jsonable(ingest_osm_density(con, Path(path)))
    return _jsonable(_ingest_density(con, Path(path), locations=locations))


# -- match / mine / plan ---------------------------------------------------------------------
def match(con, workers: int, scheduler: str | None) -> dict:
    """Map-match every unmatched trip."""
    return _jsonable(match_trips(con, vehicle=None, workers=workers, scheduler=scheduler))


def mine(con, vehicles: list[str], workers: int, scheduler: str | None) -> dict:
    """Re-mine these vehicles (one stage run): routes, transitions, segment energy, flows."""
    return _jsonable(_mine(con, vehicles=vehicles, workers=workers, scheduler=scheduler))


def plan(con, vehicles: list[str], problem: str, cfg, workers: int, scheduler: str | None) -> dict:
    """Re-plan these vehicles' schedules for one problem (one stage run)."""
    return _jsonable(_plan(con, vehicles=vehicles, problem=problem, energy=cfg.energy_statistic, workers=workers,
                           scheduler=scheduler))


# -- validate / export -----------------------------------------------------------------------
def validate(con, vehicle: str, cfg, db_path: Path) -> dict:
    """SUMO replay of a sample of the vehicle's trips; report under ``cfg.report_dir``."""
    return _jsonable(_validate(con, vehicle=vehicle, trips=cfg.validate_trips, report_dir=cfg.report_dir / vehicle,
                               budget_kwh=cfg.budget_kwh))


def export(con, vehicle: str, problem: str, out: Path, cfg, knowledge=None) -> dict:
    """Write the vehicle's schedule table for ``problem`` to ``out`` (signed with ``[export] key``);
    ``knowledge``: the policy's planning knowledge when already built (on a worker)."""
    return _jsonable(export_vehicle(con, vehicle=vehicle, out=out, problem=problem, key=cfg.export_key,
                                    valid_days=cfg.export_valid_days, knowledge=knowledge))


def export_ok(path: Path, cfg) -> bool:
    """True when ``path`` is a file the vehicle loader accepts (digests, schema), signed with the
    configured key (if any), and less than half of its validity has passed; else it is written again."""
    if not Path(path).is_file():
        return False
    try:
        hd = VehicleSchedule.load(Path(path)).header
    except ScheduleFileError:  # tampered, truncated, wrong schema: write it again
        return False
    if cfg.export_key is not None and hd["key_id"] != key_id(load_private_key(cfg.export_key).public_key()):
        return False
    made, ends = datetime.fromisoformat(hd["created_at"]), datetime.fromisoformat(hd["expires_at"])
    return datetime.now(timezone.utc) < made + (ends - made) / 2
