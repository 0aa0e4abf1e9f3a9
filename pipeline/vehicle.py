"""What the car runs: load an exported schedule file, verify it, answer x(segment, E, hour).

Standard library only (this module may be copied onto the vehicle alone). File layout:

    line 1   ``KERB-SCHEDULE``                      (magic)
    line 2   header: one line of JSON               (self-describing, see ``HEADER_KEYS``)
    rest     payload: zlib-compressed bytes         (``payload_bytes`` long, ``payload_sha256``)

Decompressed payload: a 4-byte little-endian length, that many bytes of JSON index
(``{"origins": [...], "hours": 24, "kind": "closed_form"}``), then packed little-endian
float64 arrays ``a[O*H]`` and ``c[O*H]`` (row-major: origin, then hour). For every problem
the car's EV fraction is ``x = 1 if c <= 0 else clamp((E - a) / c, 0, 1)``.
"""

from __future__ import annotations

import hashlib
import json
import sys
import time
import zlib
from array import array

try:  # inside kerb the CLI turns this into one error line; on the car it is a plain Exception
    from pipeline.errors import KerbError as _Base
except ImportError:  # pragma: no cover
    _Base = Exception

MAGIC = b"KERB-SCHEDULE\n"
SCHEMA_VERSION = 1
HEADER_KEYS = ("format", "schema_version", "vehicle_id", "network_fingerprint", "problem", "energy",
               "created_at", "hours", "n_origins", "kind", "compression", "payload_bytes", "payload_sha256",
               "header_sha256")


class ScheduleFileError(_Base):
    """The file is not a valid kerb schedule (truncated, altered, wrong version)."""


def header_digest(header: dict) -> str:
    """SHA-256 of the header's canonical JSON without its own ``header_sha256`` field."""
    h = {k: v for k, v in header.items() if k != "header_sha256"}
    return hashlib.sha256(json.dumps(h, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def _arr(code: str, buf: memoryview, n: int, off: int) -> tuple[array, int]:
    a = array(code)
    size = a.itemsize * n
    if off + size > len(buf):
        raise ScheduleFileError("payload shorter than its index says")
    a.frombytes(buf[off:off + size])
    if sys.byteorder == "big":
        a.byteswap()
    return a, off + size


class VehicleSchedule:
    """A verified schedule file in memory; :meth:`x` answers in about a microsecond."""

    def __init__(self, header: dict, table: dict, kind: str):
        self.header = header
        self.kind = kind
        self.hours = int(header["hours"])
        self._t = table
        self.sections: dict[str, bytes] = {}   # name -> bytes of the payload's extra sections

    @classmethod
    def load(cls, path) -> "VehicleSchedule":
        """Read and verify a file; raises :class:`ScheduleFileError` saying what is wrong."""
        try:
            with open(path, "rb") as fh:
                raw = fh.read()
        except OSError as e:
            raise ScheduleFileError(f"{path}: cannot read: {e.strerror or e}") from None
        if not raw.startswith(MAGIC):
            raise ScheduleFileError(f"{path}: not a kerb schedule file (bad magic line)")
        nl = raw.find(b"\n", len(MAGIC))
        if nl < 0:
            raise ScheduleFileError(f"{path}: truncated: header line incomplete")
        try:
            header = json.loads(raw[len(MAGIC):nl])
            if not isinstance(header, dict):
                raise ValueError("not an object")
        except ValueError as e:
            raise ScheduleFileError(f"{path}: header is not valid JSON ({e})") from None
        missing = [k for k in HEADER_KEYS if k not in header]
        if missing:
            raise ScheduleFileError(f"{path}: header lacks {', '.join(missing)}")
        if header.get("schema_version") != SCHEMA_VERSION:
            raise ScheduleFileError(f"{path}: schema_version {header.get('schema_version')!r} not supported "
                                    f"(this loader reads {SCHEMA_VERSION})")
        if header_digest(header) != header["header_sha256"]:
            raise ScheduleFileError(f"{path}: header altered (header_sha256 does not match)")
        payload = raw[nl + 1:]
        want = int(header["payload_bytes"])
        if len(payload) < want:
            raise ScheduleFileError(f"{path}: truncated: payload has {len(payload)} of {want} bytes")
        if len(payload) > want:
            raise ScheduleFileError(f"{path}: {len(payload) - want} unexpected bytes after the payload")
        if hashlib.sha256(payload).hexdigest() != header["payload_sha256"]:
            raise ScheduleFileError(f"{path}: payload altered or corrupted (SHA-256 mismatch)")
        try:
            body = memoryview(zlib.decompress(payload))
        except zlib.error as e:
            raise ScheduleFileError(f"{path}: payload does not decompress ({e})") from None
        return cls._parse(header, body, path)

    @classmethod
    def _parse(cls, header: dict, body: memoryview, path) -> "VehicleSchedule":
        n = int.from_bytes(body[:4], "little")
        index = json.loads(bytes(body[4:4 + n]))
        origins, H, kind = index["origins"], int(index["hours"]), index["kind"]
        off = 4 + n
        m = len(origins) * H
        if kind != "closed_form":
            raise ScheduleFileError(f"{path}: unknown payload kind {kind!r}")
        a, off = _arr("d", body, m, off)
        c, off = _arr("d", body, m, off)
        table = {s: tuple((a[o * H + h], c[o * H + h]) for h in range(H)) for o, s in enumerate(origins)}
        sections = {}
        for name, size in index.get("sections", []):  # car-side sections (#18: geometry)
            if off + int(size) > len(body):
                raise ScheduleFileError(f"{path}: payload shorter than its index says (section {name})")
            sections[str(name)], off = bytes(body[off:off + int(size)]), off + int(size)
        if off != len(body):
            raise ScheduleFileError(f"{path}: payload longer than its index says")
        sched = cls(header, table, kind)
        sched.sections = sections
        return sched

    def __contains__(self, segment: str) -> bool:
        return segment in self._t

    def x(self, segment: str, remaining_kwh: float, hour: int | None = None) -> float:
        """EV fraction on ``segment`` with ``remaining_kwh`` left, at ``hour`` (default: now, local).

        Raises
        ------
        ScheduleFileError
            Unknown segment (no stored route passes it) or hour out of range.
        """
        if hour is None:
            hour = time.localtime().tm_hour
        try:
            entry = self._t[segment][hour]
        except KeyError:
            raise ScheduleFileError(f"segment {segment!r} is not in the schedule (no stored route passes it)") from None
        except (IndexError, TypeError):
            raise ScheduleFileError(f"hour must be 0..{self.hours - 1}, got {hour!r}") from None
        if hour < 0:
            raise ScheduleFileError(f"hour must be 0..{self.hours - 1}, got {hour!r}")
        a, c = entry
        if c <= 0:
            return 1.0
        v = (remaining_kwh - a) / c
        return 0.0 if v <= 0.0 else (1.0 if v >= 1.0 else v)


def load(path) -> VehicleSchedule:
    """Shorthand for :meth:`VehicleSchedule.load`."""
    return VehicleSchedule.load(path)
