"""Battery input of the car: CAN frames (python-can + cantools, integrating V·I) or an energy feed.

Both yield :class:`Reading` objects in time order: the pack energy drawn since the stream began
(kWh, discharge positive, regeneration negative) and, when the bus has it, the speed. The
runtime subtracts the value at ignition to get the energy used on the trip.

CAN: the frames are a candump log (``candump -l`` lines from a file, a pipe or ``-``), decoded
with the DBC and the signal map kerb's ingest uses (:mod:`pipeline.ingest.signals`). Power is
``V · I`` of each battery frame; it is held from the previous battery frame to this one (the
simulator's frames carry the state of the interval they close, so the rectangle rule reproduces
the pack's energy). A gap between battery frames longer than ``max_gap_s`` is not integrated:
the runtime reports the energy as stale instead of guessing.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

from pipeline.car.streams import parse_time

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

    Attributes
    ----------
    missing : str
        Empty, or why there is no battery energy (the map or the DBC lacks the pack's current or
        voltage): the runtime then reports ``no_battery_signal``.
    frames, decoded, bad : int
        Frames read, battery/speed frames decoded, lines or frames that could not be used.
        Only frames of the mapped messages are parsed by python-can; the rest are counted.
    """

    def __init__(self, dbc, signals=None, max_gap_s: float = MAX_GAP_S):
        import cantools

        from pipeline.ingest.signals import load_signal_map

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
        self._ids: dict[int, list[tuple[str, str]]] = {}
        for q in ("hv_current_a", "hv_voltage_v", "speed_kmh"):
            if q in sig:
                msg = self.db.get_message_by_name(sig[q][0])
                self._ids.setdefault(msg.frame_id, []).append((sig[q][1], q))
        self.scale = dict(self.map.scale)
        self.frames = self.decoded = self.bad = 0
        self.battery_frames = 0

    def readings(self, lines: Iterable[str]) -> Iterator[Reading]:
        """Readings from candump lines (a battery frame or a speed frame each)."""
        import can

        used, last_t = 0.0, None
        cur = volt = None
        channels = self.map.channels
        offset = self.map.time_offset_s
        reader = can.CanutilsLogReader(_Lines(lines, self))
        it = iter(reader)
        while True:
            try:
                msg = next(it)
            except StopIteration:
                return
            except (ValueError, IndexError):  # python-can on a malformed line: skip it, keep reading
                self.bad += 1
                continue
            if msg.is_error_frame or msg.is_remote_frame:
                continue
            if channels and str(msg.channel) not in channels:
                continue
            want = self._ids.get(msg.arbitration_id)
            if not want:
                continue
            try:
                vals = self.db.decode_message(msg.arbitration_id, bytes(msg.data), decode_choices=False)
            except Exception:  # a frame the DBC cannot decode (short, bad multiplexer): one bad frame
                self.bad += 1
                continue
            self.decoded += 1
            t = float(msg.timestamp) + offset
            got = {q: float(vals[s]) * self.scale.get(q, 1.0) for s, q in want if s in vals}
            if "speed_kmh" in got and len(got) == 1:
                yield Reading(t, None, got["speed_kmh"] / 3.6)
                continue
            cur = got.get("hv_current_a", cur)
            volt = got.get("hv_voltage_v", volt)
            if self.missing or cur is None or volt is None or not (math.isfinite(cur) and math.isfinite(volt)):
                continue
            self.battery_frames += 1
            p = cur * volt
            if last_t is not None:
                dt = t - last_t
                if 0.0 < dt <= self.max_gap_s:
                    used += p * dt / 3.6e6
            last_t = t
            yield Reading(t, used, got["speed_kmh"] / 3.6 if "speed_kmh" in got else None)


class _Lines:
    """candump text lines for python-can's reader, blank or unparseable lines left out."""

    def __init__(self, lines: Iterable[str], owner: CanEnergy):
        self.lines, self.owner = lines, owner

    def __iter__(self):
        want = self.owner._ids
        for line in self.lines:
            s = line.strip()
            if not s:
                continue
            h = s.find("#")
            if not s.startswith("(") or h < 0:
                self.owner.bad += 1
                continue
            # Frames of messages the car does not read never reach python-can (most of a bus).
            try:
                fid = int(s[s.rindex(" ", 0, h) + 1:h], 16)
            except ValueError:
                self.owner.bad += 1
                continue
            self.owner.frames += 1
            if fid in want:
                yield s

    def close(self):
        close = getattr(self.lines, "close", None)
        if close:
            close()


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
