"""The vehicle export file's container: signed header + compressed payload, read with hard caps.

Standard library plus ``cryptography`` (the car imports this module). What the payload
means is :mod:`pipeline.vehicle`'s business; this module only writes and reads the box::

    line 1   ``KERB-SCHEDULE``            magic
    line 2   header: one line of JSON     at most MAX_HEADER_BYTES, fields in HEADER_TYPES
    rest     payload_bytes of zlib data   inflating to exactly uncompressed_bytes

The Ed25519 ``signature`` covers the magic and the canonical JSON of the header without the
``signature`` field; the header holds the payload's SHA-256, so one check covers both. The
reader checks, in this order and before reading a payload byte: regular file, total size,
magic, header line length, JSON, field types and ranges, header digest, signature and key id,
expiry, vehicle, network, version against the car's state; then it reads exactly the
declared payload, checks its digest and inflates it with an output cap.

What the car does on a refusal: it keeps the file (and state) it accepted last and goes on
answering from it; the refused file is reported and never replaces the good one.
"""

from __future__ import annotations

import base64
import hashlib
import json
import math
import os
import zlib
from datetime import datetime, timedelta, timezone

from pipeline.keys import key_id
from pipeline.safeio import UnsafePathError, open_regular, read_small, write_atomic

try:  # inside kerb the CLI turns this into one error line; on the car it is a plain Exception
    from pipeline.errors import KerbError as _Base
except ImportError:  # pragma: no cover
    _Base = Exception

MAGIC = b"KERB-SCHEDULE\n"
FORMAT = "kerb-vehicle-schedule"
SCHEMA_VERSION = 3  # 3: trie_policy layout 3 (one shared segment table, profile-coded thresholds)
#: Hours of the day every hourly profile has (d_s(h), flows, schedules, the file's tables):
#: defined once here, the file format's, and imported by the planner and the export.
HOURS = 24
MAX_HEADER_BYTES = 64 * 1024
MAX_PAYLOAD_BYTES = 32 * 1024 * 1024
MAX_UNCOMPRESSED_BYTES = 256 * 1024 * 1024
MAX_ORIGINS = 5_000_000
MAX_FILE_BYTES = len(MAGIC) + MAX_HEADER_BYTES + 1 + MAX_PAYLOAD_BYTES
_STATE_CAP = 64 * 1024

#: Header fields and their types (``bool`` never counts as an int).
HEADER_TYPES = {
    "format": str, "schema_version": int, "vehicle_id": str, "network_fingerprint": str, "problem": str,
    "energy": str, "created_at": str, "expires_at": str, "version": int, "key_id": (str, type(None)),
    "hours": int, "n_origins": int, "kind": str, "compression": str, "payload_bytes": int,
    "uncompressed_bytes": int, "payload_sha256": str, "header_sha256": str,
}
HEADER_KEYS = tuple(HEADER_TYPES)


class ScheduleFileError(_Base):
    """The file is not a valid kerb schedule (truncated, altered, unsigned, stale, foreign...)."""


def _canon(obj: dict) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


def header_digest(header: dict) -> str:
    """SHA-256 of the header's canonical JSON without ``header_sha256`` and ``signature``."""
    return hashlib.sha256(_canon({k: v for k, v in header.items()
                                  if k not in ("header_sha256", "signature")})).hexdigest()


def _signed_bytes(header: dict) -> bytes:
    return MAGIC + _canon({k: v for k, v in header.items() if k != "signature"})


def _utc(s: str) -> datetime:
    t = datetime.fromisoformat(s)
    return t if t.tzinfo else t.replace(tzinfo=timezone.utc)


def build(fields: dict, body: bytes, signing_key=None, valid_days: float = 30.0, now: datetime | None = None) -> bytes:
    """The bytes of a container holding ``body`` (compressed here) under ``fields``.

    Parameters
    ----------
    fields : dict
        vehicle_id, network_fingerprint, problem, energy, version, n_origins, kind (and any
        extra informative keys); the container fields are filled in here.
    body : bytes
        The uncompressed payload.
    signing_key : Ed25519PrivateKey, optional
        Unsigned when None (the car refuses such a file; kerb's own checks accept it).
    valid_days : float
        Expiry = creation + this many days.
    """
    if not (isinstance(valid_days, (int, float)) and math.isfinite(valid_days) and 0 < valid_days <= 3660):
        raise ScheduleFileError(f"valid_days must be in (0, 3660], got {valid_days!r}")
    if len(body) > MAX_UNCOMPRESSED_BYTES:
        raise ScheduleFileError(f"payload is {len(body)} bytes uncompressed (the car reads at most {MAX_UNCOMPRESSED_BYTES})")
    payload = zlib.compress(body, 9)
    now = now or datetime.now(timezone.utc)
    header = dict(fields)
    header.update({
        "format": FORMAT, "schema_version": SCHEMA_VERSION, "hours": HOURS, "compression": "zlib",
        "created_at": now.isoformat(timespec="seconds"),
        "expires_at": (now + timedelta(days=valid_days)).isoformat(timespec="seconds"),
        "key_id": None if signing_key is None else key_id(signing_key.public_key()),
        "payload_bytes": len(payload), "uncompressed_bytes": len(body),
        "payload_sha256": hashlib.sha256(payload).hexdigest(),
    })
    header["header_sha256"] = header_digest(header)
    _check_fields(header, "export")
    if signing_key is not None:
        header["signature"] = base64.b64encode(signing_key.sign(_signed_bytes(header))).decode()
    return MAGIC + _canon(header) + b"\n" + payload


def write(out, data: bytes, protect=()) -> None:
    """Write a container safely (see :func:`pipeline.safeio.write_atomic`); only over an older export."""
    write_atomic(out, data, protect=protect, owned_magic=MAGIC)


def _check_fields(h: dict, where) -> None:
    missing = [k for k in HEADER_KEYS if k not in h]
    if missing:
        raise ScheduleFileError(f"{where}: header lacks {', '.join(missing)}")
    for k, t in HEADER_TYPES.items():
        v = h[k]
        if isinstance(v, bool) or not isinstance(v, t):
            raise ScheduleFileError(f"{where}: header field {k} has the wrong type ({type(v).__name__})")
        if isinstance(v, str) and len(v) > 256:
            raise ScheduleFileError(f"{where}: header field {k} is {len(v)} characters long (at most 256)")
    if h["format"] != FORMAT:
        raise ScheduleFileError(f"{where}: format {h['format'][:40]!r} is not {FORMAT!r}")
    if h["schema_version"] != SCHEMA_VERSION:
        raise ScheduleFileError(f"{where}: schema_version {h['schema_version']} not supported "
                                f"(this loader reads {SCHEMA_VERSION})")
    if h["compression"] != "zlib":
        raise ScheduleFileError(f"{where}: compression {h['compression'][:40]!r} not supported (zlib)")
    if h["hours"] != HOURS:
        raise ScheduleFileError(f"{where}: hours must be {HOURS} (hour of day), got {h['hours']}")
    for k, hi in (("n_origins", MAX_ORIGINS), ("payload_bytes", MAX_PAYLOAD_BYTES),
                  ("uncompressed_bytes", MAX_UNCOMPRESSED_BYTES), ("version", 2 ** 62)):
        if not 0 <= h[k] <= hi:
            raise ScheduleFileError(f"{where}: header field {k} = {h[k]} out of range (0..{hi})")
    if h["version"] < 1:
        raise ScheduleFileError(f"{where}: header field version must be >= 1")
    for k in ("vehicle_id", "problem", "network_fingerprint"):
        if not h[k] or any(ord(c) < 32 for c in h[k]):
            raise ScheduleFileError(f"{where}: header field {k} is empty or holds control characters")
    for k in ("created_at", "expires_at"):
        try:
            _utc(h[k])
        except ValueError:
            raise ScheduleFileError(f"{where}: header field {k} is not an ISO-8601 time: {h[k][:40]!r}") from None


def _verify(h: dict, path, public_key) -> None:
    # cryptography: only signing and verifying need it
    from cryptography.exceptions import InvalidSignature

    sig = h.get("signature")
    if sig is None or h["key_id"] is None:
        raise ScheduleFileError(f"{path}: unsigned file refused (the car needs a file signed by kerb export --key)")
    want = key_id(public_key)
    if h["key_id"] != want:
        raise ScheduleFileError(f"{path}: signed with another key (key id {h['key_id'][:16]}; this car trusts {want})")
    try:
        raw = base64.b64decode(sig, validate=True) if isinstance(sig, str) and len(sig) < 200 else b""
        public_key.verify(raw, _signed_bytes(h))
    except (InvalidSignature, ValueError):
        raise ScheduleFileError(f"{path}: signature does not verify (forged or altered file)") from None


def read_header(f, path) -> dict:
    """Magic and header of an open container, with every cap and type check (no payload read)."""
    if f.read(len(MAGIC)) != MAGIC:
        raise ScheduleFileError(f"{path}: not a kerb schedule file (bad magic line)")
    line = f.readline(MAX_HEADER_BYTES + 1)
    if not line.endswith(b"\n"):
        if len(line) > MAX_HEADER_BYTES:
            raise ScheduleFileError(f"{path}: header line longer than {MAX_HEADER_BYTES} bytes")
        raise ScheduleFileError(f"{path}: truncated: header line incomplete")
    try:
        header = json.loads(line, parse_constant=lambda c: (_ for _ in ()).throw(ValueError(f"{c} not allowed")))
    except RecursionError:
        raise ScheduleFileError(f"{path}: header is not valid JSON (nested too deeply)") from None
    except ValueError as e:
        raise ScheduleFileError(f"{path}: header is not valid JSON ({str(e)[:80]})") from None
    if not isinstance(header, dict):
        raise ScheduleFileError(f"{path}: header is not valid JSON (not an object)")
    _check_fields(header, path)
    if header_digest(header) != header["header_sha256"]:
        raise ScheduleFileError(f"{path}: header altered (header_sha256 does not match)")
    return header


def read(path, public_key=None, vehicle_id: str | None = None, network_fingerprint: str | None = None,
         state: dict | None = None, now: datetime | None = None, check_expiry: bool | None = None) -> tuple[dict, bytes]:
    """Read and check a container; returns ``(header, uncompressed payload)``.

    Parameters
    ----------
    path : path
    public_key : Ed25519PublicKey, optional
        The key the car was provisioned with. When given, an unsigned file, a file signed by
        another key and a forged file are refused, and so are expired ones. Without it only
        the unkeyed digests are checked (kerb's own re-reading of its exports).
    vehicle_id, network_fingerprint : str, optional
        The car's identity: a file for another vehicle / network is refused.
    state : dict, optional
        The car's state (:func:`load_state`): an older version, or the same version with other
        content, is refused; so is another vehicle or network than the state's.
    now : datetime, optional
        The car's clock (default: now, UTC).
    check_expiry : bool, optional
        Default: when ``public_key`` is given.

    Raises
    ------
    ScheduleFileError
        One line naming the file and what is wrong.
    """
    try:
        f, st = open_regular(path, "schedule file")
    except UnsafePathError as e:
        raise ScheduleFileError(str(e)) from None
    with f:
        if st.st_size > MAX_FILE_BYTES:
            raise ScheduleFileError(f"{path}: {st.st_size} bytes is larger than any schedule file "
                                    f"(at most {MAX_FILE_BYTES})")
        h = read_header(f, path)
        if public_key is not None:
            _verify(h, path, public_key)
        _check_binding(h, path, vehicle_id, network_fingerprint, state, now,
                       public_key is not None if check_expiry is None else check_expiry)
        payload = f.read(h["payload_bytes"])
        if len(payload) < h["payload_bytes"]:
            raise ScheduleFileError(f"{path}: truncated: payload has {len(payload)} of {h['payload_bytes']} bytes")
        if f.read(1):
            raise ScheduleFileError(f"{path}: unexpected bytes after the payload")
    if hashlib.sha256(payload).hexdigest() != h["payload_sha256"]:
        raise ScheduleFileError(f"{path}: payload altered or corrupted (SHA-256 mismatch)")
    d = zlib.decompressobj()
    try:
        body = d.decompress(payload, h["uncompressed_bytes"] + 1)
    except zlib.error as e:
        raise ScheduleFileError(f"{path}: payload does not decompress ({e})") from None
    if len(body) != h["uncompressed_bytes"] or d.unconsumed_tail or not d.eof:
        raise ScheduleFileError(f"{path}: payload does not inflate to the {h['uncompressed_bytes']} bytes "
                                "its header declares")
    return h, body


def _check_binding(h, path, vehicle_id, network, state, now, check_expiry) -> None:
    now = now or datetime.now(timezone.utc)
    if check_expiry and _utc(h["expires_at"]) <= now:
        raise ScheduleFileError(f"{path}: expired at {h['expires_at']} (car clock {now.isoformat(timespec='seconds')})")
    state = state or {}
    vid = vehicle_id or state.get("vehicle_id")
    if vid is not None and h["vehicle_id"] != vid:
        raise ScheduleFileError(f"{path}: made for vehicle {h['vehicle_id'][:40]!r}, this is {vid!r}")
    net = network or state.get("network_fingerprint")
    if net is not None and h["network_fingerprint"] != net:
        raise ScheduleFileError(f"{path}: made for network {h['network_fingerprint'][:24]}, the car's map "
                                f"is {net[:24]}")
    last = state.get("version")
    if last is not None:
        if h["version"] < last:
            raise ScheduleFileError(f"{path}: version {h['version']} is older than the accepted version {last} "
                                    "(rollback refused)")
        if h["version"] == last and h["header_sha256"] != state.get("header_sha256"):
            raise ScheduleFileError(f"{path}: version {last} was already accepted with other content "
                                    "(refused)")


def load_state(path) -> dict:
    """The car's state file (``{}`` when it does not exist yet); refused when malformed."""
    if not os.path.lexists(os.fspath(path)):
        return {}
    try:
        raw = read_small(path, _STATE_CAP, "state file")
        s = json.loads(raw)
    except UnsafePathError as e:
        raise ScheduleFileError(str(e)) from None
    except (ValueError, RecursionError):
        raise ScheduleFileError(f"{path}: state file is not valid JSON") from None
    ok = (isinstance(s, dict) and isinstance(s.get("version"), int) and not isinstance(s.get("version"), bool)
          and all(isinstance(s.get(k), str) for k in ("vehicle_id", "network_fingerprint", "header_sha256")))
    if not ok:
        raise ScheduleFileError(f"{path}: state file lacks vehicle_id/network_fingerprint/version/header_sha256")
    return s


def save_state(path, header: dict) -> dict:
    """Record ``header`` as the last accepted file (only ever moves the version forward)."""
    s = {"vehicle_id": header["vehicle_id"], "network_fingerprint": header["network_fingerprint"],
         "version": header["version"], "header_sha256": header["header_sha256"],
         "key_id": header.get("key_id"), "accepted_at": datetime.now(timezone.utc).isoformat(timespec="seconds")}
    old = load_state(path)
    if old and old.get("version", 0) > s["version"]:
        raise ScheduleFileError(f"{path}: state holds version {old['version']}; not moving it back")
    write_atomic(path, (json.dumps(s, sort_keys=True) + "\n").encode(), owned_magic=b"{")
    return s
