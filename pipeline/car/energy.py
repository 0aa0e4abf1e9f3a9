"""Battery input of the car: CAN frames (python-can + cantools, integrating V·I) or an energy feed.

Both yield :class:`Reading` objects in time order: the pack energy drawn since the stream began
(kWh, discharge positive, regeneration negative) and, when the bus has it, the speed. The
runtime subtracts the value at ignition to get the energy used on the trip.

CAN: the frames are a candump log (``candump -l`` lines from a file, a pipe or ``-``), decoded
with the DBC (cantools, message objects looked up once) and the signal map kerb's ingest uses
(:mod:`pipeline.ingest.signals`); the candump layout is split here, not by python-can (see
:func:`_frames`). Power is
``V · I`` of each battery frame; it is held from the previous battery frame to this one (the
simulator's frames carry the state of the interval they close, so the rectangle rule reproduces
the pack's energy). A gap between battery frames longer than ``max_gap_s`` is not integrated:
the runtime reports the energy as stale instead of guessing.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

from pipeline.car.streams import parse_time
from pipeline.ingest.signals import load_signal_map

#: Battery frames further apart than this are a gap, not a step (s).
MAX_GAP_S = 2.0


@dataclass(frozen=True)
class Reading:
    """Battery state at ``t``: cumulative kWh drawn since the stream began (None: not known)."""

    t: float
    used_kwh: float | None
    speed_ms: float | None = None


class CanEnergy:
    """Energy from candump lines.

    Parameters
    ----------
    dbc : path
        The DBC (cantools).
    signals : path, optional
        The signal map (TOML, ``[signals] hv_current_a = "BATTERY.CURRENT"`` ...); without one,
        kerb's default names where the DBC has them.
    speed : bool
        Also decode the speed frames (a :class:`Reading` with ``speed_ms`` each). The runtime
        takes its speed from the GPS and leaves them undecoded: on a Prius-like bus they are
        half of the frames it would otherwise parse.

    Attributes
    ----------
    missing : str
        Empty, or why there is no battery energy (the map or the DBC lacks the pack's current or
        voltage): the runtime then reports ``no_battery_signal``.
    frames, decoded, bad : int
        Frames read, battery/speed frames decoded, lines or frames that could not be used.
        Only frames of the mapped messages are decoded; the rest are counted.
    """

    def __init__(self, dbc, signals=None, max_gap_s: float = MAX_GAP_S, speed: bool = True):
        # Only a CAN energy source needs cantools (about 0.5 s to import): a car on the energy CSV
        # feed or OBD starts without it.
        import cantools

        try:
            self.db = cantools.database.load_file(str(dbc), strict=False)
        except FileNotFoundError:
            raise ValueError(f"{dbc}: file not found") from None
        except Exception as e:  # cantools raises many parser types; all mean "not a usable DBC"
            raise ValueError(f"{dbc}: not a readable DBC: {str(e).splitlines()[0] if str(e) else type(e).__name__}") from None
        self.map = load_signal_map(signals, self.db)
        sig = self.map.signals
        self.missing = ""
        lacking = [q for q in ("hv_current_a", "hv_voltage_v") if q not in sig]
        if lacking:
            self.missing = f"the signal map/DBC has no {' or '.join(lacking)}"
        self.max_gap_s = max_gap_s
        # (frame id, extended?) -> [cantools Message, current, voltage, speed signal names or None]:
        # looked up once here, so a frame costs one dict lookup and one cantools decode.
        self._ids: dict[tuple[int, bool], list] = {}
        wanted = ("hv_current_a", "hv_voltage_v") + (("speed_kmh",) if speed else ())
        for slot, q in enumerate(("hv_current_a", "hv_voltage_v", "speed_kmh"), start=1):
            if q in sig and q in wanted:
                msg = self.db.get_message_by_name(sig[q][0])
                self._ids.setdefault((msg.frame_id, bool(msg.is_extended_frame)), [msg, None, None, None])[slot] = \
                    sig[q][1]
        self.scale = dict(self.map.scale)
        self.frames = self.decoded = self.bad = 0
        self.battery_frames = 0

    def readings(self, lines: Iterable[str]) -> Iterator[Reading]:
        """Readings from candump lines (a battery frame or a speed frame each)."""
        used, last_t = 0.0, None
        cur = volt = None
        channels = self.map.channels
        offset = self.map.time_offset_s
        kc, kv = self.scale.get("hv_current_a", 1.0), self.scale.get("hv_voltage_v", 1.0)
        ks = self.scale.get("speed_kmh", 1.0) / 3.6
        no_energy = bool(self.missing)
        gap = self.max_gap_s
        for t, chan, key, data in _frames(lines, self):
            if channels and chan not in channels:
                continue
            m, ci, vi, si = self._ids[key]
            try:
                vals = m.decode(data, decode_choices=False)
                c = float(vals[ci]) * kc if ci is not None and ci in vals else None
                v = float(vals[vi]) * kv if vi is not None and vi in vals else None
                s = float(vals[si]) * ks if si is not None and si in vals else None
            except Exception:  # a frame the DBC cannot decode (short, bad multiplexer): one bad frame
                self.bad += 1
                continue
            self.decoded += 1
            t += offset
            if c is None and v is None:
                if s is not None:
                    yield Reading(t, None, s)
                continue
            if c is not None:
                cur = c
            if v is not None:
                volt = v
            if no_energy or cur is None or volt is None or not (math.isfinite(cur) and math.isfinite(volt)):
                continue
            self.battery_frames += 1
            if last_t is not None:
                dt = t - last_t
                if 0.0 < dt <= gap:
                    used += cur * volt * dt / 3.6e6
            last_t = t
            yield Reading(t, used, s)


def _frames(lines: Iterable[str], owner: CanEnergy) -> Iterator[tuple[float, str, tuple[int, bool], bytes]]:
    """``(t, channel, (id, extended), data)`` of the frames of ``owner``'s messages in candump lines.

    candump's ``-l`` layout, ``(1767599094.001396) can0 3B0#1601305A0E270000``, is split here
    rather than by python-can's reader: at 10-20 frames per fix its general parser was most of
    the runtime's cost. CAN FD lines (``ID##F…``) still go to python-can; remote frames carry no
    data and error frames have ids no DBC message has, so neither is decoded. Frames of messages
    the car does not read are counted and dropped before any parsing of their payload.
    """
    want = owner._ids
    try:
        for line in lines:
            s = line.strip()
            if not s:
                continue
            p = s.find(") ")
            h = s.find("#", p)
            if not s.startswith("(") or p < 0 or h < 0:
                owner.bad += 1
                continue
            sp = s.find(" ", p + 2)
            try:
                fid = int(s[sp + 1:h], 16)
            except ValueError:
                owner.bad += 1
                continue
            owner.frames += 1
            # python-can's rule: more than 3 digits is an extended id (an error frame's flag bit matches none)
            key = (fid, h - sp - 1 > 3)
            if key not in want:
                continue
            body = s[h + 1:].split(" ", 1)[0]  # a trailing direction flag (candump -x) is not data
            try:
                if body.startswith("#"):
                    yield _fd_frame(s)
                    continue
                if body[:1] in ("R", "r"):
                    continue
                yield float(s[1:p]), s[p + 2:sp], key, bytes.fromhex(body)
            except (ValueError, IndexError):
                owner.bad += 1
    finally:
        close = getattr(lines, "close", None)
        if close:
            close()


def _fd_frame(line: str) -> tuple[float, str, tuple[int, bool], bytes]:
    """A CAN FD candump line, read by python-can."""
    # Only CAN FD lines need python-can (close to 1 s to import, most of the car's start-up).
    import can

    msg = next(iter(can.CanutilsLogReader(io.StringIO(line + "\n"))))
    return float(msg.timestamp), str(msg.channel), (msg.arbitration_id, bool(msg.is_extended_id)), bytes(msg.data)


def feed_readings(lines: Iterable[str]) -> Iterator[Reading]:
    """A plain feed: CSV ``t,energy_used_kwh`` (cumulative kWh, time as epoch seconds or ISO-8601)."""
    rows = csv.reader(lines)
    try:
        header = [h.strip().lower() for h in next(rows)]
    except StopIteration:
        return
    if "energy_used_kwh" not in header or not ({"t", "time"} & set(header)):
        raise ValueError("energy feed: header needs t (or time) and energy_used_kwh")
    it, ie = header.index("t" if "t" in header else "time"), header.index("energy_used_kwh")
    for row in rows:
        try:
            t, e = parse_time(row[it]), float(row[ie])
        except (IndexError, ValueError):
            continue
        if math.isfinite(t) and math.isfinite(e):
            yield Reading(t, e)
