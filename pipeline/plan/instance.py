"""Read and validate a ``kerb solve`` instance (JSON, format in INTERFACE.md).

Every problem with the file raises :class:`~pipeline.errors.KerbError` naming the file and the
field at fault (``inst.json: segments.r1.energy_kwh: must be a number >= 0, got "x"``), so the
CLI prints one line and exits 2. Nothing in here may raise anything else on bad input.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

from pipeline.constructs.route import Route
from pipeline.constructs.schedule import PROBLEMS, FleetGroup, Instance, SegmentData
from pipeline.errors import KerbError
from pipeline.safeio import read_small

#: Largest magnitude accepted for any number (energies, counts, pedestrians, caps): beyond it
#: products in the LP overflow to inf and the solver's "optimal" means nothing.
MAX_VALUE = 1e12
#: An instance file is JSON of at most this many bytes (read before parsing, regular files only).
MAX_INSTANCE_BYTES = 64 * 1024 ** 2

_TOP_KEYS = {"problem", "budget_kwh", "origin", "routes", "segments", "green_zones", "fleet", "pollutant_caps"}


class _Ctx:
    """Builds error messages prefixed with the source name."""

    def __init__(self, source: str):
        self.source = source

    def fail(self, where: str, what: str) -> None:
        raise KerbError(f"{self.source}: {where}: {what}")

    def number(self, v: Any, where: str, minimum: float | None = 0.0, strict: bool = False) -> float:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
            self.fail(where, f"must be a finite number, got {json.dumps(v)[:40]}")
        v = float(v)
        if abs(v) > MAX_VALUE:
            self.fail(where, f"must be at most {MAX_VALUE:g} in magnitude, got {v:g}")
        if minimum is not None and (v < minimum or (strict and v == minimum)):
            self.fail(where, f"must be {'>' if strict else '>='} {minimum:g}, got {v:g}")
        return v

    def string(self, v: Any, where: str) -> str:
        if not isinstance(v, str) or not v:
            self.fail(where, f"must be a non-empty string, got {json.dumps(v)[:40]}")
        return v

    def obj(self, v: Any, where: str) -> dict:
        if not isinstance(v, dict):
            self.fail(where, f"must be an object, got {type(v).__name__}")
        return v

    def items(self, v: Any, where: str, default_prefix: str, kind: str):
        """Yield (where, object, id) for each element of a list of objects with unique ids."""
        seen = set()
        for k, item in enumerate(self.lst(v, where)):
            w = f"{where}[{k}]"
            item = self.obj(item, w)
            iid = self.string(item.get("id", f"{default_prefix}{k + 1}"), f"{w}.id")
            if iid in seen:
                self.fail(f"{w}.id", f"duplicate {kind} id {iid!r}")
            seen.add(iid)
            yield w, item, iid

    def lst(self, v: Any, where: str) -> list:
        if not isinstance(v, list):
            self.fail(where, f"must be a list, got {type(v).__name__}")
        return v


def _routes(ctx: _Ctx, v: Any, where: str, segments: dict) -> tuple[Route, ...]:
    out = []
    for w, r, rid in ctx.items(v, where, "R", "route"):
        segs = ctx.lst(r.get("segments"), f"{w}.segments")
        if not segs:
            ctx.fail(f"{w}.segments", "must not be empty")
        segs = tuple(ctx.string(s, f"{w}.segments[{j}]") for j, s in enumerate(segs))
        for j, s in enumerate(segs):
            if s not in segments:
                ctx.fail(f"{w}.segments[{j}]", f"segment {s!r} is not in 'segments'")
        count = ctx.number(r.get("count", 1), f"{w}.count", 0.0, strict=True)
        out.append(Route(rid, segs, count))
    if not out:
        ctx.fail(where, "needs at least one route")
    return tuple(out)


def _check_origin(ctx: _Ctx, origin: str, routes: tuple[Route, ...], where: str) -> None:
    if not any(origin in r.segments for r in routes):
        ctx.fail(where, f"origin {origin!r} is on none of the routes")


def parse_instance(data: Any, source: str = "instance") -> Instance:
    """Validate a decoded instance and build an :class:`Instance`.

    Parameters
    ----------
    data : object
        The decoded JSON document.
    source : str
        Name used in error messages (the file path).

    Returns
    -------
    Instance

    Raises
    ------
    KerbError
        Naming the field at fault.
    """
    ctx = _Ctx(source)
    data = ctx.obj(data, "top level")
    unknown = sorted(set(data) - _TOP_KEYS)
    if unknown:
        ctx.fail(unknown[0], f"unknown field (known: {', '.join(sorted(_TOP_KEYS))})")
    problem = data.get("problem", "expected")
    if problem not in PROBLEMS:
        ctx.fail("problem", f"must be one of {', '.join(PROBLEMS)}, got {json.dumps(problem)[:40]}")
    segs_raw = ctx.obj(data.get("segments"), "segments")
    if not segs_raw:
        ctx.fail("segments", "must not be empty")
    segments = {}
    for sid, sd in segs_raw.items():
        w = f"segments.{sid}"
        if not sid:
            ctx.fail("segments", "segment ids must be non-empty")
        sd = ctx.obj(sd, w)
        if "energy_kwh" not in sd:
            ctx.fail(f"{w}.energy_kwh", "missing")
        segments[sid] = SegmentData(
            energy_kwh=ctx.number(sd["energy_kwh"], f"{w}.energy_kwh"),
            pedestrians=ctx.number(sd.get("pedestrians", 0.0), f"{w}.pedestrians"),
            flow=ctx.number(sd.get("flow", 1.0), f"{w}.flow"),
        )
    green = ctx.lst(data.get("green_zones", []), "green_zones")
    green_set = set()
    for j, g in enumerate(green):
        g = ctx.string(g, f"green_zones[{j}]")
        if g not in segments:
            ctx.fail(f"green_zones[{j}]", f"segment {g!r} is not in 'segments'")
        green_set.add(g)
    caps_raw = ctx.obj(data.get("pollutant_caps", {}), "pollutant_caps")
    caps = {}
    for sid, c in caps_raw.items():
        if sid not in segments:
            ctx.fail(f"pollutant_caps.{sid}", f"segment {sid!r} is not in 'segments'")
        caps[sid] = ctx.number(c, f"pollutant_caps.{sid}")
    fleet_raw = data.get("fleet")
    if fleet_raw is not None:
        groups = []
        for w, g, gid in ctx.items(fleet_raw, "fleet", "g", "group"):
            origin = ctx.string(g.get("origin"), f"{w}.origin")
            routes = _routes(ctx, g.get("routes"), f"{w}.routes", segments)
            _check_origin(ctx, origin, routes, f"{w}.origin")
            groups.append(FleetGroup(
                group_id=gid,
                vehicles=ctx.number(g.get("vehicles", 1), f"{w}.vehicles", 0.0, strict=True),
                budget_kwh=ctx.number(g.get("budget_kwh"), f"{w}.budget_kwh"),
                origin=origin,
                routes=routes,
            ))
        if not groups:
            ctx.fail("fleet", "needs at least one group")
        return Instance(problem=problem, segments=segments, green_zones=frozenset(green_set),
                        fleet=tuple(groups), pollutant_caps=caps)
    if caps:
        ctx.fail("pollutant_caps", "needs 'fleet' (caps bound the units of a fleet of vehicles)")
    origin = ctx.string(data.get("origin"), "origin")
    routes = _routes(ctx, data.get("routes"), "routes", segments)
    _check_origin(ctx, origin, routes, "origin")
    return Instance(
        problem=problem,
        segments=segments,
        budget_kwh=ctx.number(data.get("budget_kwh"), "budget_kwh"),
        origin=origin,
        routes=routes,
        green_zones=frozenset(green_set),
    )


def _bounded_int(s: str) -> int:
    if len(s) > 20:
        raise ValueError(f"integer of {len(s)} digits (at most 20)")
    return int(s)


def load_instance(path: str | Path) -> Instance:
    """Read an instance file; every failure is a :class:`KerbError` naming the file (and field)."""
    p = Path(path)
    if not os.path.lexists(p):
        raise KerbError(f"{p}: no such file")
    try:  # regular files only, size capped: /dev/zero or a FIFO is refused unread
        text = read_small(p, MAX_INSTANCE_BYTES, "instance file").decode("utf-8")
    except UnicodeDecodeError as e:
        raise KerbError(f"{p}: cannot read: {e}") from None
    try:
        data = json.loads(text, parse_int=_bounded_int)
    except json.JSONDecodeError as e:
        raise KerbError(f"{p}: not valid JSON: {e.msg} at line {e.lineno} column {e.colno}") from None
    except RecursionError:
        raise KerbError(f"{p}: not valid JSON: nested too deeply") from None
    except ValueError as e:  # an integer literal too long to be a value
        raise KerbError(f"{p}: not valid JSON: {e}") from None
    return parse_instance(data, str(p))
