"""What the car runs: load an exported schedule file, verify it, answer the EV fraction x.

Standard library plus ``cryptography``: with :mod:`pipeline.vehicle_payload` (the payload read
into tables), :mod:`pipeline.payload` and :mod:`pipeline.packing` (its blocks), and
:mod:`pipeline.carfile`, :mod:`pipeline.keys` and :mod:`pipeline.safeio` (the signed container)
this module may be copied onto the vehicle alone. The file layout is :mod:`pipeline.vehicle_payload`'s;
this module decides.

``closed_form`` files answer from the origin's row: ``x = 1 if c <= 0 else clamp((E - a)/c, 0, 1)``.
``trie_policy`` files (the adaptive budget-safe policy, the default): the car keeps
the segments driven since ignition (the *prefix*) and its trie node: entering a segment, the
node moves to its child of that segment (or its grandchild: one stored segment the car did not
report, a connector too short for its matcher); where there is none (the driver left the stored
route, or started mid-route) it re-anchors on the node of that segment whose path agrees
with the longest tail of the prefix (the route store's back-off), and where no stored route
passes the segment the segment's Markov fallback threshold answers while the trip keeps its
node (the next stored segment continues from it). Then
``x = 1 if c <= 0 else clamp((E - a)/c, 0, 1)``, which never plans more than the energy left
(``x·c <= E - a`` and ``a >= 0``). Executing x: the first x·L metres of the segment are
electric, except while the car is slower than ``ev_min_speed_ms`` (standing at a light, in a
queue): then it is petrol (:func:`electric_now`; an older file without the field: 0, none).
"""

from __future__ import annotations

import math
import operator
import time
from typing import NamedTuple

from pipeline import carfile
from pipeline.carfile import HEADER_KEYS, MAGIC, SCHEMA_VERSION, ScheduleFileError, header_digest  # noqa: F401
from pipeline.vehicle_payload import KINDS, read_payload, valid_min_speed  # noqa: F401  (this module's API)


#: uint16 threshold code of "never electric" in ``trie_policy`` payloads.
NEVER = 65535
#: Longest tail of the prefix compared when the car re-anchors on the trie (segments).
ANCHOR_DEPTH = 64
#: Whether a segment one stored segment beyond the trip's node continues the trip there
#: (:meth:`VehicleSchedule._skip`) before the car re-anchors on the longest tail.
SKIP_ONE = True
#: Speed under which an electric stretch is driven petrol (m/s), the export's default. Standing or
#: creeping, the electric drive draws the auxiliaries' ~0.9 Wh/s and avoids next to no NOx (the
#: engine of the HBEFA4 plug-in hybrid emits none at standstill and ~0.005 mg/s at 1 m/s): the
#: energy is worth more where the car moves (``python -m bench policy_lab``, issue #13).
EV_MIN_SPEED_MS = 1.0


def electric_now(planned_ev: bool, speed_ms: float | None, min_speed_ms: float) -> bool:
    """The car's mode for the coming step: electric where the plan's x makes this stretch
    electric and the car (at its last known speed) is not standing or creeping."""
    return planned_ev and (speed_ms is None or speed_ms >= min_speed_ms)


class Decision(NamedTuple):
    """One answer of :meth:`VehicleSchedule.decision`.

    Attributes
    ----------
    x : float
        EV fraction of the segment being entered, in [0, 1].
    source : str
        ``"route"`` (trie node of the stored routes), ``"markov"`` (off the stored routes: the
        Markov fallback of the segment), ``"origin"`` (a ``closed_form`` file's origin table),
        or ``"unknown"`` (nothing known of the segment: x = 0, the budget is kept). With no energy
        left x is 0 whatever the source.
    threshold_kwh : float or None
        a: the energy kept for what may follow (inf = never electric here).
    cost_kwh : float or None
        c: the planned (conservative) energy of the whole segment in EV mode.
    """

    x: float
    source: str
    threshold_kwh: float | None = None
    cost_kwh: float | None = None


def _clamp(remaining_kwh: float, a: float, c: float) -> float:
    if c <= 0:
        return 1.0
    v = (remaining_kwh - a) / c
    return 0.0 if v <= 0.0 else (1.0 if v >= 1.0 else v)


class VehicleSchedule:
    """A verified schedule file in memory; :meth:`x` answers in about a microsecond."""

    def __init__(self, header: dict, table: dict, kind: str):
        self._last = None  # (prefix, node) of the last decision: the next entry costs one step
        self.header = header
        self.kind = kind
        self.hours = int(header["hours"])
        self._t = table
        self.sections: dict[str, bytes] = {}   # name -> bytes of the payload's extra sections
        self.segments: list[str] | None = None  # trie_policy: the shared segment table (geometry.decode)
        self.ev_min_speed_ms = float(table.get("ev_min_speed_ms", 0.0)) if kind == "trie_policy" else 0.0

    @classmethod
    def load(cls, path, public_key=None, state: dict | None = None, vehicle_id: str | None = None,
             network_fingerprint: str | None = None, now=None) -> "VehicleSchedule":
        """Read and verify a file; raises :class:`ScheduleFileError` saying what is wrong.

        ``public_key`` (the car's provisioned Ed25519 key) makes the signature, key id and
        expiry checked; ``state`` / ``vehicle_id`` / ``network_fingerprint`` bind the file to
        this car (see :func:`pipeline.carfile.read`). Without a key only the digests are
        checked: kerb re-reading its own exports; the car always passes its key.
        """
        header, body = carfile.read(path, public_key, vehicle_id, network_fingerprint, state, now)
        kind, table, sections = read_payload(header, memoryview(body), path)
        sched = cls(header, table, kind)
        sched.sections = sections
        if kind == "trie_policy":  # the table the geometry section's indices refer to
            sched.segments = table["segments"]
        return sched

    def __contains__(self, segment: str) -> bool:
        if self.kind == "closed_form":
            return segment in self._t
        return segment in self._t["fb"] or (-1, segment) in self._t["child"]

    def _hour(self, hour: int | None) -> int:
        if hour is None:  # the thresholds are per UTC hour, as the density tables (and the car runtime)
            return time.gmtime().tm_hour
        try:
            h = operator.index(hour)
        except TypeError:
            h = -1
        if isinstance(hour, bool) or not 0 <= h < self.hours:
            raise ScheduleFileError(f"hour must be 0..{self.hours - 1}, got {hour!r}")
        return h

    def decision(self, segment: str, remaining_kwh: float, hour: int | None = None,
                 prefix=None) -> Decision:
        """The EV fraction of ``segment`` and where it came from (see :class:`Decision`).

        Parameters
        ----------
        segment : str
            The segment the car is entering.
        remaining_kwh : float
            EV energy left of the trip's budget (kWh).
        hour : int, optional
            Hour of day 0..23, UTC as the export's thresholds (default: now, UTC).
        prefix : sequence of str, optional
            The segments driven since ignition, ending with ``segment`` (default: ``[segment]``,
            as if the trip started here). Only ``trie_policy`` files use it.

        Returns
        -------
        Decision

        Raises
        ------
        ScheduleFileError
            Hour out of range, a prefix not ending with ``segment``, or (``closed_form``
            files, whose table is the contract there) a segment no stored route passes.
        """
        h = self._hour(hour)
        if isinstance(remaining_kwh, bool) or not isinstance(remaining_kwh, (int, float)) \
                or not math.isfinite(remaining_kwh):
            raise ScheduleFileError(f"remaining energy must be a finite number of kWh, got {remaining_kwh!r}")
        if prefix is None:
            prefix = (segment,)
        elif not prefix or prefix[-1] != segment:
            raise ScheduleFileError(f"prefix must end with the segment {segment!r}")
        t = self._t
        if self.kind == "closed_form":
            try:
                a, c = t[segment][h]
            except KeyError:
                raise ScheduleFileError(f"segment {segment!r} is not in the schedule "
                                        "(no stored route passes it)") from None
            return Decision(_clamp(remaining_kwh, a, c) if remaining_kwh > 0 else 0.0, "origin", a, c)
        prefix = list(prefix)
        last = self._last
        if last is not None and len(last[0]) == len(prefix) - 1 and last[0] == prefix[:-1]:
            state, node = self._step(last[1], prefix, len(prefix) - 1)  # the car's usual call: one more segment
        else:
            state = node = -1
            for k in range(len(prefix)):
                state, node = self._step(state, prefix, k)
        self._last = (prefix, state)
        return self._answer(node, segment, remaining_kwh, h)

    def _step(self, state: int | None, prefix, k: int) -> tuple[int | None, int | None]:
        """(state, node) after entering ``prefix[k]`` from trie node ``state``: its child, else
        the anchor. A segment no stored route passes (node None: a connector the matcher left
        out between two pieces of a trip, or a short detour) keeps the state, so that the trip
        goes on from the node it had reached when it comes back to a stored route."""
        if state is not None:
            nxt = self._t["child"].get((state, prefix[k]))
            if nxt is not None:
                return nxt, nxt
            nxt = self._skip(state, prefix[k])
            if nxt is not None:
                return nxt, nxt
        node = self._anchor(prefix, k)
        return (state if node is None else node), node

    def _skip(self, state: int, segment: str) -> int | None:
        """The most driven grandchild of ``state`` on ``segment``, if the skip is allowed: a
        segment the car did not report between two stored ones (a connector too short for its
        matcher, or one the simulator's network merged into a junction) keeps the trip on its
        own branch instead of re-anchoring on a one-segment tail, which would pick the most
        driven node of ``segment`` anywhere (another start's subtree, another route's counts)."""
        if not SKIP_ONE or state < 0:
            return None
        parent = self._t["parent"]
        for c in self._t["at"].get(segment, ()):
            p = parent[c]
            if p >= 0 and parent[p] == state:
                return c
        return None

    def _anchor(self, prefix, k: int) -> int | None:
        """Where ``prefix[:k + 1]`` left the trie: the node of ``prefix[k]`` whose path agrees
        with the longest tail of the prefix (up to :data:`ANCHOR_DEPTH` segments; ties: the most
        driven), as the route store's back-off does; None when no stored route passes it."""
        t = self._t
        cands = t["at"].get(prefix[k])
        if not cands:
            return None
        parent, name = t["parent"], t["name"]
        best, best_m = None, 0
        for c in cands:
            m, j, i = 1, parent[c], k - 1
            while j >= 0 and i >= 0 and m < ANCHOR_DEPTH and name[j] == prefix[i]:
                m, j, i = m + 1, parent[j], i - 1
            if m > best_m:
                best, best_m = c, m
                if m >= ANCHOR_DEPTH or m > k:
                    break
        return best

    def _answer(self, node: int | None, segment: str, remaining_kwh: float, h: int) -> Decision:
        """The decision at trie ``node`` (None: off the stored routes, the fallback of ``segment``)."""
        t = self._t
        if node is not None:
            code, c, source = t["a"][node * t["H"] + h], t["cost"][node], "route"
        else:
            j = t["fb"].get(segment)
            if j is None:
                return Decision(0.0, "unknown")
            code, c, source = t["fb_a"][j * t["H"] + h], t["fb_cost"][j], "markov"
        if code == NEVER:
            return Decision(0.0, source, float("inf"), c)
        a = code * t["q"]
        return Decision(_clamp(remaining_kwh, a, c) if remaining_kwh > 0 else 0.0, source, a, c)

    def trip(self) -> "Trip":
        """A new trip from ignition: :meth:`Trip.enter` at every segment entry (O(1) per entry)."""
        return Trip(self)

    def decide(self, segment: str, remaining_kwh: float, hour: int | None = None, prefix=None) -> float:
        """EV fraction x of ``segment`` with ``remaining_kwh`` left, ``prefix`` driven since
        ignition, at ``hour``: :meth:`decision`'s ``x`` (the car's call at every segment entry)."""
        return self.decision(segment, remaining_kwh, hour, prefix).x

    def x(self, segment: str, remaining_kwh: float, hour: int | None = None) -> float:
        """EV fraction on ``segment`` with ``remaining_kwh`` left, at ``hour`` (UTC; default: now),
        as if the trip started on ``segment`` (``prefix = [segment]``).

        Raises
        ------
        ScheduleFileError
            Unknown segment (nothing in the file knows it) or hour out of range.
        """
        d = self.decision(segment, remaining_kwh, hour)
        if d.source == "unknown":
            raise ScheduleFileError(f"segment {segment!r} is not in the schedule (no stored route passes it)")
        return d.x


class Trip:
    """One trip since ignition: the car's state between segment entries.

    Equivalent to calling :meth:`VehicleSchedule.decision` with the whole prefix each time, but
    it keeps the trie node of the prefix driven so far, so an entry costs one lookup.

    Examples
    --------
    >>> trip = schedule.trip()                        # doctest: +SKIP
    >>> trip.enter("s1", remaining_kwh=0.22, hour=8)  # doctest: +SKIP
    Decision(x=0.0, source='route', threshold_kwh=0.0598, cost_kwh=0.0536)
    """

    def __init__(self, schedule: VehicleSchedule):
        self.schedule = schedule
        self.prefix: list[str] = []
        self._state: int | None = -1   # trie node the trip goes on from (kept across unknown segments)
        self._node: int | None = -1    # trie node of the segment entered last (None: off the routes)

    def enter(self, segment: str, remaining_kwh: float, hour: int | None = None) -> Decision:
        """The car enters ``segment`` with ``remaining_kwh`` of the budget left: its decision.
        Entering the segment it is already on (a repeated call) does not extend the prefix."""
        sched = self.schedule
        if sched.kind != "trie_policy":
            if not self.prefix or self.prefix[-1] != segment:
                self.prefix.append(segment)
            return sched.decision(segment, remaining_kwh, hour, self.prefix)
        prefix = self.prefix
        if not prefix or prefix[-1] != segment:
            prefix.append(segment)
            self._state, self._node = sched._step(self._state, prefix, len(prefix) - 1)
        return sched._answer(self._node, segment, remaining_kwh, self._h(hour))

    def peek(self, segment: str, remaining_kwh: float, hour: int | None = None) -> Decision:
        """The decision :meth:`enter` would give on entering ``segment`` next, without entering
        it: the car's look-ahead one step before a boundary. The trip's cursor does not move, so
        the next :meth:`enter` still costs one lookup."""
        sched = self.schedule
        if sched.kind != "trie_policy":
            return sched.decision(segment, remaining_kwh, hour)  # blind to the prefix
        if self.prefix and self.prefix[-1] == segment:
            node = self._node
        else:
            _, node = sched._step(self._state, self.prefix + [segment], len(self.prefix))
        return sched._answer(node, segment, remaining_kwh, self._h(hour))

    def _h(self, hour) -> int:
        # the hot path: a plain int hour in range needs no checking
        sched = self.schedule
        return hour if type(hour) is int and 0 <= hour < sched.hours else sched._hour(hour)


def load(path, public_key=None, **kw) -> VehicleSchedule:
    """Shorthand for :meth:`VehicleSchedule.load`."""
    return VehicleSchedule.load(path, public_key, **kw)
