"""The export as the runtime sees it: verified file -> plan, geometry and budget, behind one seam.

The runtime never talks to :mod:`pipeline.vehicle` (or the signed container) directly: it asks a
:class:`Policy` for ``decide(segment, remaining_kwh, hour, prefix)``, the trip budget and the
geometry section. :func:`load_policy` is the one place that knows how the file is read and
verified, so a new file layout (a trip-aware policy, a signed container) changes this module
only.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from pipeline.car.geometry import Geometry, GeometryError, decode
from pipeline.carfile import load_state, save_state
from pipeline.keys import load_public_key
from pipeline.vehicle import VehicleSchedule


#: Trip budget when neither the export nor the caller states one (kWh): ``kerb validate``'s
#: default, the paper's 5 % of a 4.4 kWh pack.
DEFAULT_BUDGET_KWH = 0.22


class PolicyError(Exception):
    """The export cannot be used: the runtime answers ``hybrid`` (reason ``invalid_export``)."""


@dataclass
class Policy:
    """A loaded export.

    Attributes
    ----------
    schedule : object
        The loaded schedule (``decide(segment, E, hour, prefix)`` or ``x(segment, E, hour)``).
    geometry : Geometry
    budget_kwh : float or None
        EV energy for one trip (the loader's caller's, else the export header's, else 0.22).
    header : dict
    """

    schedule: object
    geometry: Geometry
    budget_kwh: float | None
    header: dict

    def __post_init__(self):
        self._trip_aware = callable(getattr(self.schedule, "decide", None))
        #: the export's execution rule: petrol below this speed on an electric stretch (m/s)
        self.ev_min_speed_ms = float(getattr(self.schedule, "ev_min_speed_ms", 0.0) or 0.0)
        self._covers: dict[str, bool] = {}
        self._trip = None  # the schedule's Trip cursor, kept in step with the runtime's prefix

    def covers(self, segment: str) -> bool:
        """True when the plan has an answer for ``segment`` (else it is a successor only)."""
        hit = self._covers.get(segment)
        if hit is None:
            decision = getattr(self.schedule, "decision", None)
            if decision is not None:  # the trip-aware file knows nodes and fallbacks: ask it
                hit = decision(segment, 1.0, 12, [segment]).source != "unknown"
            else:
                hit = segment in self.schedule
            self._covers[segment] = hit
        return hit

    def decide(self, segment: str, remaining_kwh: float, hour: int, prefix: Sequence[str]) -> float:
        """EV fraction in [0, 1] on entering ``segment``, the last of ``prefix`` (raises for a
        segment the plan does not cover)."""
        trip = self._cursor(prefix)
        if trip is not None:
            return self._clamp(trip.enter(segment, remaining_kwh, hour).x, segment)
        if self._trip_aware:
            return self._clamp(self.schedule.decide(segment, remaining_kwh, hour, list(prefix)), segment)
        return self._clamp(self.schedule.x(segment, remaining_kwh, hour), segment)

    def peek(self, segment: str, remaining_kwh: float, hour: int, prefix: Sequence[str]) -> float:
        """The fraction :meth:`decide` will give ``segment`` once it follows ``prefix`` (the
        look-ahead), without moving the trip's cursor."""
        trip = self._cursor(prefix)
        if trip is not None:
            return self._clamp(trip.peek(segment, remaining_kwh, hour).x, segment)
        if self._trip_aware:
            return self._clamp(self.schedule.decide(segment, remaining_kwh, hour, [*prefix, segment]), segment)
        return self._clamp(self.schedule.x(segment, remaining_kwh, hour), segment)

    def _cursor(self, prefix: Sequence[str]):
        """The schedule's :class:`pipeline.vehicle.Trip` at the end of ``prefix``: moved forward
        when the prefix grew, rebuilt when it changed otherwise (a new trip, a segment taken
        back), None for a schedule without trips."""
        make = getattr(self.schedule, "trip", None)
        if make is None or getattr(self.schedule, "kind", None) != "trie_policy":
            return None  # a closed-form table is blind to the prefix
        trip, n = self._trip, len(prefix)
        if trip is None or len(trip.prefix) > n or trip.prefix != list(prefix[:len(trip.prefix)]):
            trip = self._trip = make()
        for seg in prefix[len(trip.prefix):]:
            trip.enter(seg, 0.0, 0)  # moves the cursor; the answer is asked for below
        return trip

    @staticmethod
    def _clamp(x, segment: str) -> float:
        x = float(x)
        if not math.isfinite(x):
            raise PolicyError(f"the plan answered {x!r} on {segment}")
        return 0.0 if x <= 0.0 else (1.0 if x >= 1.0 else x)


def _budget(header: dict, schedule) -> float | None:
    """The trip budget the export states (header ``budget_kwh`` or ``settings.budget_kwh``)."""
    for src in (getattr(schedule, "settings", None), header.get("settings"), header):
        if isinstance(src, dict) and src.get("budget_kwh") is not None:
            return float(src["budget_kwh"])
    return None


def load_policy(path, public_key=None, state=None, budget_kwh: float | None = None) -> Policy:
    """Read, verify and unpack an export for the runtime.

    Parameters
    ----------
    path : path
        The export file.
    public_key : path, optional
        The signing key's public half: signature, key id and expiry are checked. Without it only
        the file's digests are (kerb re-reading its own exports, e.g. in a benchmark); the car
        (``kerb vehicle run``) always passes one.
    state : path, optional
        The car's state file: an export older than the last accepted one is refused; an
        accepted one moves the state forward.
    budget_kwh : float, optional
        The trip budget, overriding the export's header field ``budget_kwh`` (which ``kerb
        export --budget-kwh`` writes); with neither, :data:`DEFAULT_BUDGET_KWH`.

    Raises
    ------
    PolicyError
        Whatever makes the file unusable, in one line.
    """
    try:
        sched = _load_schedule(path, public_key, state)
    except PolicyError:
        raise
    except Exception as e:  # every loader error (and any bug in it) means "no usable plan"
        raise PolicyError(str(e).splitlines()[0] if str(e) else type(e).__name__) from None
    header = dict(getattr(sched, "header", {}) or {})
    raw = (getattr(sched, "sections", None) or {}).get("geometry")
    if not raw:
        raise PolicyError(f"{path}: the export has no geometry section (re-export with this kerb)")
    try:
        geo = decode(raw, getattr(sched, "segments", None))  # indices into the shared segment table
    except GeometryError as e:
        raise PolicyError(f"{path}: {e}") from None
    b = budget_kwh if budget_kwh is not None else _budget(header, sched)
    if b is None:
        b = DEFAULT_BUDGET_KWH
    if b is not None and not (math.isfinite(b) and b >= 0):
        raise PolicyError(f"{path}: trip budget {b!r} is not a non-negative number")
    return Policy(sched, geo, b, header)


def _load_schedule(path, public_key, state):
    """The one place that knows the file layout: the signed container of :mod:`pipeline.carfile`
    read by :mod:`pipeline.vehicle` (signature, key id, expiry, version against the state)."""
    key = load_public_key(public_key) if public_key is not None else None
    st = load_state(state) if state is not None else {}
    sched = VehicleSchedule.load(path, key, state=st)
    if state is not None and st.get("version") != sched.header["version"]:
        save_state(state, sched.header)  # accepted: older files are refused from now on
    return sched
