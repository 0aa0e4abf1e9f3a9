"""What the car runs: load an exported schedule file, verify it, answer x(segment, E, hour).

Standard library plus ``cryptography`` (with :mod:`pipeline.carfile`, :mod:`pipeline.keys` and
:mod:`pipeline.safeio` this module may be copied onto the vehicle alone). The container (magic,
signed JSON header, capped zlib payload, version/expiry/vehicle/network checks) is
:mod:`pipeline.carfile`'s; this module parses the payload.

Decompressed payload: a 4-byte little-endian length, that many bytes of JSON index
(``{"origins": [...], "hours": 24, "kind": "closed_form"}``), then packed little-endian
float64 arrays ``a[O*H]`` and ``c[O*H]`` (row-major: origin, then hour). For every problem
the car's EV fraction is ``x = 1 if c <= 0 else clamp((E - a) / c, 0, 1)``.
"""

from __future__ import annotations

import json
import math
import sys
import time
from array import array

from pipeline import carfile
from pipeline.carfile import HEADER_KEYS, MAGIC, SCHEMA_VERSION, ScheduleFileError, header_digest  # noqa: F401


def _arr(code: str, buf: memoryview, n: int, off: int) -> tuple[array, int]:
    a = array(code)
    size = a.itemsize * n
    if off + size > len(buf):
        raise ScheduleFileError("payload shorter than its index says")
    a.frombytes(buf[off:off + size])
    if sys.byteorder == "big":
        a.byteswap()
    return a, off + size


def _check_index(index, header: dict, path) -> tuple[list, int, str]:
    """The payload index's origins, hours and kind, checked against the header."""
    if not isinstance(index, dict):
        raise ScheduleFileError(f"{path}: malformed payload index (not an object)")
    origins, H, kind = index.get("origins"), index.get("hours"), index.get("kind")
    if not isinstance(origins, list) or not all(isinstance(o, str) for o in origins):
        raise ScheduleFileError(f"{path}: malformed payload index (origins must be a list of strings)")
    if len(set(origins)) != len(origins):
        raise ScheduleFileError(f"{path}: malformed payload index (an origin appears twice)")
    if len(origins) != header["n_origins"]:
        raise ScheduleFileError(f"{path}: payload has {len(origins)} origins, header says n_origins = "
                                f"{header['n_origins']}")
    if isinstance(H, bool) or H != header["hours"]:
        raise ScheduleFileError(f"{path}: payload hours {H!r} differ from the header's {header['hours']}")
    if kind != header["kind"]:
        raise ScheduleFileError(f"{path}: payload kind {kind!r} differs from the header's {header['kind']!r}")
    return origins, H, kind


class VehicleSchedule:
    """A verified schedule file in memory; :meth:`x` answers in about a microsecond."""

    def __init__(self, header: dict, table: dict, kind: str):
        self.header = header
        self.kind = kind
        self.hours = int(header["hours"])
        self._t = table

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
        try:
            return cls._parse(header, memoryview(body), path)
        except ScheduleFileError:
            raise
        except (ValueError, KeyError, TypeError, IndexError, AttributeError, RecursionError, OverflowError) as e:
            raise ScheduleFileError(f"{path}: malformed payload index ({type(e).__name__}: {str(e)[:80]})") from None

    @classmethod
    def _parse(cls, header: dict, body: memoryview, path) -> "VehicleSchedule":
        n = int.from_bytes(body[:4], "little")
        if len(body) < 4 or 4 + n > len(body):
            raise ScheduleFileError(f"{path}: malformed payload index (length {n} beyond the payload)")
        index = json.loads(bytes(body[4:4 + n]))
        origins, H, kind = _check_index(index, header, path)
        off = 4 + n
        m = len(origins) * H
        if kind != "closed_form":
            raise ScheduleFileError(f"{path}: unknown payload kind {kind!r}")
        a, off = _arr("d", body, m, off)
        c, off = _arr("d", body, m, off)
        if not all(map(math.isfinite, a)) or not all(map(math.isfinite, c)):
            raise ScheduleFileError(f"{path}: payload holds NaN or infinite energies")
        table = {s: tuple((a[o * H + h], c[o * H + h]) for h in range(H)) for o, s in enumerate(origins)}
        if off != len(body):
            raise ScheduleFileError(f"{path}: payload longer than its index says")
        return cls(header, table, kind)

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
        if not isinstance(remaining_kwh, (int, float)) or not math.isfinite(remaining_kwh):
            raise ScheduleFileError(f"remaining energy must be a finite number of kWh, got {remaining_kwh!r}")
        a, c = entry
        if c <= 0:
            return 1.0
        v = (remaining_kwh - a) / c
        return 0.0 if v <= 0.0 else (1.0 if v >= 1.0 else v)


def load(path, public_key=None, **kw) -> VehicleSchedule:
    """Shorthand for :meth:`VehicleSchedule.load`."""
    return VehicleSchedule.load(path, public_key, **kw)
