"""GPS input of the car: NMEA 0183, gpsd JSON or kerb's GPS CSV, from a file, pipe or serial port.

:func:`open_lines` turns a source name into text lines (a regular file, ``-`` for stdin, a FIFO,
a serial device through ``pyserial``, or a pyserial URL such as ``loop://`` or
``socket://127.0.0.1:2947``). :func:`read_fixes` detects the format from the first non-blank
line and yields :class:`Fix` objects; a line it cannot use is counted in ``stats`` and skipped,
never raised (a GPS stream always holds some garbage: a cut sentence at start-up, a bad
checksum).
"""

from __future__ import annotations

import csv
import io
import ipaddress
import json
import math
import os
import stat
import sys
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from datetime import date, datetime, timezone

import serial

#: Knots to m/s.
KNOT_MS = 0.514444
#: Serial line speed when none is given (NMEA 0183's standard 4800 baud is too slow for 5 Hz
#: receivers; most USB receivers talk 9600).
DEFAULT_BAUD = 9600


@dataclass(frozen=True)
class Fix:
    """One position fix: epoch seconds, degrees, speed (m/s, None when not reported)."""

    t: float
    lat: float
    lon: float
    speed_ms: float | None = None
    energy_used_kwh: float | None = None   # a CSV feed may carry the battery's energy counter
    line: int = 0


@dataclass
class StreamStats:
    """What a reader saw: format, fixes, skipped lines (with the first reason)."""

    format: str = ""
    lines: int = 0
    fixes: int = 0
    skipped: int = 0
    first_problem: str = ""
    reasons: dict = field(default_factory=dict)

    def skip(self, line: int, why: str) -> None:
        self.skipped += 1
        self.reasons[why] = self.reasons.get(why, 0) + 1
        if not self.first_problem:
            self.first_problem = f"line {line}: {why}"


class SourceError(Exception):
    """A source cannot be opened (missing file, unknown device)."""


def is_live(src: str) -> bool:
    """True for stdin, FIFOs, character devices and URLs (data arrives while we run)."""
    if src == "-" or "://" in src:
        return True
    try:
        mode = os.stat(src).st_mode
    except OSError:
        return False
    return stat.S_ISFIFO(mode) or stat.S_ISCHR(mode) or stat.S_ISSOCK(mode)


def open_lines(src: str, baud: int = DEFAULT_BAUD) -> Iterator[str]:
    """Text lines of a source (``-``, a path, a FIFO, a serial device or a pyserial URL).

    Raises
    ------
    SourceError
        When the source cannot be opened.
    """
    if src == "-":
        return _text_lines(sys.stdin.buffer)
    if "://" in src:
        return _serial_lines(src, baud, url=True)
    try:
        mode = os.stat(src).st_mode
    except OSError as e:
        raise SourceError(f"{src}: cannot open: {e.strerror or e}") from None
    if stat.S_ISCHR(mode):
        return _serial_lines(src, baud, url=False)
    if stat.S_ISDIR(mode):
        raise SourceError(f"{src}: is a folder, not a stream")
    try:
        fh = open(src, "rb", buffering=0 if stat.S_ISFIFO(mode) else -1)
    except OSError as e:
        raise SourceError(f"{src}: cannot open: {e.strerror or e}") from None
    return _text_lines(fh)


def _text_lines(fh) -> Iterator[str]:
    try:
        for raw in fh:
            yield raw.decode("ascii", errors="replace") if isinstance(raw, bytes) else raw
    finally:
        if fh is not sys.stdin.buffer:
            fh.close()


def _serial_lines(src: str, baud: int, url: bool) -> Iterator[str]:
    if url and src.split("://", 1)[0] in ("socket", "rfc2217"):  # a network port: this machine only
        host = src.split("://", 1)[1].rsplit(":", 1)[0].strip("[]")
        try:
            loop = host == "localhost" or ipaddress.ip_address(host).is_loopback
        except ValueError:
            loop = False
        if not loop:
            raise SourceError(f"{src}: a network GPS source must be on this machine (a loopback address)")

    try:
        port = serial.serial_for_url(src, baudrate=baud, timeout=1.0) if url else serial.Serial(src, baud, timeout=1.0)
    except (serial.SerialException, ValueError) as e:
        raise SourceError(f"{src}: cannot open serial port: {e}") from None
    return port_lines(port)


def port_lines(port) -> Iterator[str]:
    """Lines from an open pyserial port; stops when the port closes or returns EOF."""
    buf = b""
    try:
        while True:
            try:
                chunk = port.read(port.in_waiting or 1)
            except (serial.SerialException, OSError):
                break
            if not chunk:  # a read timeout: a live port has no end, the loop's clock sees the silence
                if not port.is_open:
                    break
                continue
            buf += chunk
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                yield line.decode("ascii", errors="replace") + "\n"
    finally:
        port.close()
    if buf:
        yield buf.decode("ascii", errors="replace")


# -- formats ---------------------------------------------------------------------------------

def detect(first: str) -> str:
    """``nmea``, ``gpsd`` or ``csv`` from a stream's first non-blank line."""
    s = first.lstrip("\ufeff").strip()
    if s.startswith(("$", "!")):
        return "nmea"
    if s.startswith("{"):
        return "gpsd"
    return "csv"


def read_fixes(lines: Iterable[str], stats: StreamStats | None = None, fmt: str | None = None) -> Iterator[Fix]:
    """Fixes of a stream, format detected from its first non-blank line unless ``fmt`` is given."""
    stats = stats if stats is not None else StreamStats()
    it = iter(lines)
    head: list[str] = []
    for line in it:
        stats.lines += 1
        head.append(line)
        if line.strip():
            break
    if not head or not head[-1].strip():
        return
    stats.format = fmt or detect(head[-1])
    reader = {"nmea": _nmea, "gpsd": _gpsd, "csv": _csv}[stats.format]
    offset = len(head) - 1

    def rest():
        yield from head[-1:]
        for line in it:
            stats.lines += 1
            yield line

    for fx in reader(rest(), stats, offset):
        stats.fixes += 1
        yield fx


def _finite(*v) -> bool:
    return all(isinstance(x, float) and math.isfinite(x) for x in v)


def _nmea(lines: Iterable[str], stats: StreamStats, offset: int) -> Iterator[Fix]:
    # Only an NMEA source needs pynmea2 (gpsd JSON and CSV sources start without it). Imported at the
    # top, a live run's first fixes beat a file energy feed to the loop and the energy then runs
    # > 10 s ahead: a stale_gps decision (test_car_runtime's stdin test fails 2 runs of 2).
    import pynmea2

    day: date | None = None
    seen_rmc = False
    n_gga = 0
    last_t = None
    for n, line in enumerate(lines, start=offset + 1):
        s = line.strip()
        if not s:
            continue
        try:
            msg = pynmea2.parse(s, check=True)
        except (pynmea2.ParseError, pynmea2.ChecksumError, pynmea2.SentenceTypeError, ValueError, TypeError) as e:
            stats.skip(n, f"not an NMEA sentence ({type(e).__name__})")
            continue
        kind = getattr(msg, "sentence_type", "")
        try:
            if kind == "RMC":
                seen_rmc = True
                if msg.datestamp is not None:
                    day = msg.datestamp
                if msg.status != "A" or msg.timestamp is None or day is None:
                    stats.skip(n, "RMC without a valid fix")
                    continue
                spd = float(msg.spd_over_grnd) * KNOT_MS if msg.spd_over_grnd not in (None, "") else None
            elif kind == "GGA" and not seen_rmc:
                # GGA (no date) only when the receiver sends no RMC: a receiver sending both sends
                # an RMC within the first epochs, so the first two GGAs wait for it.
                n_gga += 1
                if n_gga <= 2:
                    continue
                if not msg.gps_qual or msg.timestamp is None:
                    stats.skip(n, "GGA without a fix")
                    continue
                spd = None
            else:
                continue
            lat, lon = float(msg.latitude), float(msg.longitude)
            ts = msg.timestamp
            d = day or datetime.now(timezone.utc).date()
            t = datetime(d.year, d.month, d.day, ts.hour, ts.minute, ts.second, ts.microsecond,
                         tzinfo=timezone.utc).timestamp()
        except (ValueError, TypeError, AttributeError) as e:
            stats.skip(n, f"{kind} sentence with bad fields ({type(e).__name__})")
            continue
        if last_t is not None and t < last_t - 43200:  # time of day wrapped past midnight, no new date
            t += 86400.0
        if not _finite(lat, lon) or (lat == 0.0 and lon == 0.0):
            stats.skip(n, "no position")
            continue
        last_t = t
        yield Fix(t, lat, lon, spd, None, n)


def parse_time(v: str) -> float:
    """Epoch seconds from a number or an ISO-8601 text (``Z`` or an offset; naive = UTC)."""
    v = v.strip()
    try:
        return float(v)
    except ValueError:
        pass
    dt = datetime.fromisoformat(v.replace("Z", "+00:00"))
    if dt.tzinfo is None:
        dt = dt.replace(tzinfo=timezone.utc)
    return dt.timestamp()


def _gpsd(lines: Iterable[str], stats: StreamStats, offset: int) -> Iterator[Fix]:
    for n, line in enumerate(lines, start=offset + 1):
        s = line.strip()
        if not s:
            continue
        try:
            rep = json.loads(s)
        except ValueError:
            stats.skip(n, "not a JSON report")
            continue
        if not isinstance(rep, dict) or rep.get("class") != "TPV":
            continue
        try:
            if int(rep.get("mode", 0)) < 2:
                stats.skip(n, "TPV without a fix (mode < 2)")
                continue
            t = parse_time(str(rep["time"]))
            lat, lon = float(rep["lat"]), float(rep["lon"])
            spd = float(rep["speed"]) if rep.get("speed") is not None else None
        except (KeyError, ValueError, TypeError):
            stats.skip(n, "TPV lacks time/lat/lon")
            continue
        if not _finite(lat, lon, t):
            stats.skip(n, "TPV with a non-finite value")
            continue
        yield Fix(t, lat, lon, spd, None, n)


_ROLES = {"t": ("t", "time", "timestamp", "utc", "datetime", "unix_time_s"),
          "lat": ("lat", "latitude", "latitude_deg"), "lon": ("lon", "lng", "longitude", "longitude_deg"),
          "speed_kmh": ("speed_kmh",), "speed_ms": ("speed_ms", "speed_mps", "speed"),
          "energy": ("energy_used_kwh",)}


def _csv(lines: Iterable[str], stats: StreamStats, offset: int) -> Iterator[Fix]:
    rows = csv.reader(lines)
    try:
        header = [h.strip().lower().lstrip("\ufeff") for h in next(rows)]
    except StopIteration:
        return
    col = {r: next((header.index(a) for a in names if a in header), None) for r, names in _ROLES.items()}
    if col["t"] is None or col["lat"] is None or col["lon"] is None:
        stats.skip(offset + 1, "CSV header lacks t/lat/lon")
        return
    for n, row in enumerate(rows, start=offset + 2):
        if not row or not any(c.strip() for c in row):
            continue
        try:
            t = parse_time(row[col["t"]])
            lat, lon = float(row[col["lat"]]), float(row[col["lon"]])
            spd = None
            if col["speed_kmh"] is not None and row[col["speed_kmh"]].strip():
                spd = float(row[col["speed_kmh"]]) / 3.6
            elif col["speed_ms"] is not None and row[col["speed_ms"]].strip():
                spd = float(row[col["speed_ms"]])
            e = float(row[col["energy"]]) if col["energy"] is not None and row[col["energy"]].strip() else None
        except (IndexError, ValueError):
            stats.skip(n, "row with a missing or non-numeric field")
            continue
        if not _finite(t, lat, lon) or (lat == 0.0 and lon == 0.0):
            stats.skip(n, "row without a usable position")
            continue
        yield Fix(t, lat, lon, spd, e, n)


def nmea_lines(fixes: Iterable[tuple]) -> Iterator[str]:
    """``$GPGGA`` + ``$GPRMC`` sentences for ``(t, lat, lon, speed_ms[, course_deg])`` tuples
    (tests, bench replays, :mod:`pipeline.validate.record`)."""
    # NMEA writing is server side (tests, benches, validation's recorder): pynmea2 as above.
    import pynmea2

    for t, lat, lon, spd, *course in fixes:
        dt = datetime.fromtimestamp(t, timezone.utc)
        hms = dt.strftime("%H%M%S") + f".{dt.microsecond // 10000:02d}"
        la = f"{int(abs(lat)):02d}{(abs(lat) % 1) * 60:07.4f}"
        lo = f"{int(abs(lon)):03d}{(abs(lon) % 1) * 60:07.4f}"
        ns, ew = ("N" if lat >= 0 else "S"), ("E" if lon >= 0 else "W")
        kn = f"{(spd or 0.0) / KNOT_MS:.2f}"
        gga = pynmea2.GGA("GP", "GGA", (hms, la, ns, lo, ew, "1", "08", "0.9", "10.0", "M", "0.0", "M", "", ""))
        rmc = pynmea2.RMC("GP", "RMC", (hms, "A", la, ns, lo, ew, kn, f"{course[0] if course else 0.0:.1f}", dt.strftime("%d%m%y"), "", "", "A"))
        yield str(gga) + "\r\n"
        yield str(rmc) + "\r\n"


def text_stream(text: str) -> io.StringIO:
    """A text as a line source (tests)."""
    return io.StringIO(text)
