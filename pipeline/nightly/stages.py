"""The stage functions the nightly batch calls, behind one small interface.

Each stage is owned by its own module (``pipeline.network``, ``pipeline.ingest``, ...); this
module only looks them up (lazily: importing the nightly must stay cheap) and passes the
options from ``kerb.toml``. Keyword arguments a stage does not declare are not passed, so a
stage may grow options without breaking the batch.
"""

from __future__ import annotations

import importlib
import inspect
from pathlib import Path
from typing import Any, Callable

from pipeline.errors import KerbError


def _find(candidates: list[tuple[str, str]]) -> Callable | None:
    for module, name in candidates:
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as e:
            # Only "the stage module is not there"; a missing dependency inside it is a bug.
            if e.name and (module == e.name or module.startswith(e.name + ".")):
                continue
            raise
        fn = getattr(mod, name, None)
        if callable(fn):
            return fn
    return None


def _need(what: str, candidates: list[tuple[str, str]]) -> Callable:
    fn = _find(candidates)
    if fn is None:
        raise KerbError(f"nightly: the {what} stage is not available in this installation "
                        f"(looked for {', '.join(m + '.' + n for m, n in candidates)})")
    return fn


def _call(fn: Callable, *args, **kwargs) -> Any:
    """Call ``fn`` with the keyword arguments it accepts."""
    sig = inspect.signature(fn)
    if not any(p.kind is p.VAR_KEYWORD for p in sig.parameters.values()):
        kwargs = {k: v for k, v in kwargs.items() if k in sig.parameters}
    return fn(*args, **kwargs)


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
    from pipeline.db import artefact_dir

    fn = _need("network", [("pipeline.network", "build_network"), ("pipeline.network.build", "build_network")])
    return _jsonable(_call(fn, con, cfg.osm, max_segment_m=cfg.max_segment_m,
                           sumo_dir=artefact_dir(db_path), build_sumo=cfg.build_sumo))


# -- ingest ----------------------------------------------------------------------------------
_INGEST = {
    "gps": [("pipeline.ingest.gps_load", "ingest_gps"), ("pipeline.ingest", "ingest_gps")],
    "can": [("pipeline.ingest.can_load", "ingest_can"), ("pipeline.ingest.can", "ingest_can"),
            ("pipeline.ingest", "ingest_can")],
    "obd": [("pipeline.ingest.obd_load", "ingest_obd"), ("pipeline.ingest.obd", "ingest_obd"),
            ("pipeline.ingest", "ingest_obd")],
}


def ingest(con, kind: str, files: list[Path], inbox) -> dict:
    """Ingest new files of one kind for one vehicle inbox."""
    fn = _need(f"ingest {kind}", _INGEST[kind])
    return _jsonable(_call(fn, con, [str(f) for f in files], vehicle=inbox.vehicle_id,
                           dbc=inbox.dbc, signals=inbox.signals, pids=inbox.pids))


def ingest_can_batch(con, files: list[Path], inbox, workers: int, scheduler: str | None,
                     decoded: dict | None = None, shas: dict | None = None) -> dict:
    """Ingest a vehicle's new CAN logs together (decoded in parallel, few transactions)."""
    fn = _need("ingest can (batch)", [("pipeline.ingest.can_batch", "ingest_can_batch")])
    out = _call(fn, con, [str(f) for f in files], vehicle=inbox.vehicle_id, dbc=inbox.dbc, signals=inbox.signals,
                workers=workers, scheduler=scheduler, decoded=decoded, shas=shas)
    return dict(_jsonable(out), errors=list(out.get("errors", [])))


def ingest_gps_batch(con, files: list[Path], inbox, workers: int, scheduler: str | None,
                     parsed: dict | None = None, shas: dict | None = None) -> dict:
    """Ingest a vehicle's new GPS files together (parsed in parallel, one transaction)."""
    fn = _need("ingest gps (batch)", [("pipeline.ingest.gps_batch", "ingest_gps_batch")])
    out = _call(fn, con, [str(f) for f in files], vehicle=inbox.vehicle_id, workers=workers, scheduler=scheduler,
                parsed=parsed, shas=shas)
    return dict(_jsonable(out), errors=list(out.get("errors", [])))


def ingest_density(con, path: Path, locations: Path | None, osm: bool = False) -> dict:
    """Ingest one pedestrian-density file (``osm``: the OpenStreetMap proxy from that OSM file)."""
    if osm:
        from pipeline.mine.density_osm import ingest_osm_density

        return _jsonable(ingest_osm_density(con, Path(path)))
    fn = _need("ingest density", [("pipeline.mine.density", "ingest_density"), ("pipeline.mine", "ingest_density"),
                                  ("pipeline.ingest", "ingest_density")])
    return _jsonable(_call(fn, con, Path(path), locations=locations))


# -- match / mine / plan ---------------------------------------------------------------------
def match(con, workers: int, scheduler: str | None) -> dict:
    """Map-match every unmatched trip."""
    fn = _need("match", [("pipeline.match.stage", "match_trips"), ("pipeline.match", "match_trips")])
    return _jsonable(_call(fn, con, vehicle=None, workers=workers, scheduler=scheduler))


def mine(con, vehicles: list[str], workers: int, scheduler: str | None) -> dict:
    """Re-mine these vehicles (one stage run): routes, transitions, segment energy, flows."""
    fn = _need("mine", [("pipeline.mine.stage", "mine"), ("pipeline.mine", "mine")])
    return _jsonable(_call(fn, con, vehicles=vehicles, workers=workers, scheduler=scheduler))


def plan(con, vehicles: list[str], problem: str, cfg, workers: int, scheduler: str | None) -> dict:
    """Re-plan these vehicles' schedules for one problem (one stage run)."""
    fn = _need("plan", [("pipeline.plan.stage", "plan"), ("pipeline.plan", "plan")])
    return _jsonable(_call(fn, con, vehicles=vehicles, problem=problem, energy=cfg.energy_statistic,
                           workers=workers, scheduler=scheduler))


# -- validate / export -----------------------------------------------------------------------
_VALIDATE = [("pipeline.validate.stage", "validate"), ("pipeline.validate", "validate")]


def has_validate() -> bool:
    """True when the validate stage is installed."""
    return _find(_VALIDATE) is not None


def validate(con, vehicle: str, cfg, db_path: Path) -> dict:
    """SUMO replay of a sample of the vehicle's trips; report under ``cfg.report_dir``."""
    fn = _need("validate", _VALIDATE)
    return _jsonable(_call(fn, con, vehicle=vehicle, trips=cfg.validate_trips, report_dir=cfg.report_dir / vehicle,
                           budget_kwh=cfg.budget_kwh))


_EXPORT = [("pipeline.export", "export_vehicle")]
_LOAD = [("pipeline.vehicle", "load")]


def export(con, vehicle: str, problem: str, out: Path, cfg=None, knowledge=None) -> dict:
    """Write the vehicle's schedule table for ``problem`` to ``out`` (signed with ``[export] key``);
    ``knowledge``: the policy's planning knowledge when already built (on a worker)."""
    fn = _need("export", _EXPORT)
    key = getattr(cfg, "export_key", None)
    return _jsonable(_call(fn, con, vehicle=vehicle, out=out, problem=problem, key=key,
                           valid_days=getattr(cfg, "export_valid_days", 30.0), knowledge=knowledge))


def export_ok(path: Path, cfg=None) -> bool:
    """True when ``path`` exists, the vehicle-side loader accepts it (digests, schema), it is signed
    with the configured key (if any) and less than half of its validity has passed."""
    if not Path(path).is_file():
        return False
    load = _find(_LOAD)
    if load is None:
        return True
    try:
        sched = load(Path(path))
    except Exception:  # any refusal (tampered, truncated, wrong schema) means: write it again
        return False
    hd = getattr(sched, "header", None)
    if not isinstance(hd, dict) or "expires_at" not in hd:
        return True
    from datetime import datetime, timezone

    from pipeline.keys import key_id, load_private_key

    key = getattr(cfg, "export_key", None)
    if key is not None and hd.get("key_id") != key_id(load_private_key(key).public_key()):
        return False
    made, ends = datetime.fromisoformat(hd["created_at"]), datetime.fromisoformat(hd["expires_at"])
    return datetime.now(timezone.utc) < made + (ends - made) / 2
