"""Hostile inputs shared by the tests and ``bench/bench_hostile.py`` (a test fixture the bench reuses).

* :func:`sample_export` — a small signed schedule file made by the real export code path
  (``pipeline.plan.vehicle_file.closed_form_payload`` + :func:`pipeline.carfile.build`).
* :func:`mutate` — an attacker's edit of a file: header values, payload values or raw bytes
  changed, then both SHA-256 digests recomputed (the attacker has no key, so the signature
  is kept or replaced by garbage).
* :func:`fuzz_loader` — loads many mutations with the car's public key and counts what
  happened: accepted (must be 0), refused with one line, or any other exception (a crash).
* writers of a gzip bomb, a 10^6-column header and a long line.
"""

from __future__ import annotations

import base64
import gzip
import hashlib
import json
import random
import struct
import zlib
from pathlib import Path

from pipeline import carfile


def sample_rows(n_origins: int = 5, seed: int = 0) -> list[tuple]:
    """Schedule rows (origin, hour, a_kwh, e_kwh) for ``n_origins`` × 24 hours."""
    rng = random.Random(seed)
    return [(f"s{o}", h, rng.uniform(0, 0.05), rng.uniform(0, 0.02)) for o in range(n_origins) for h in range(24)]


def sample_export(folder: Path, vehicle: str = "car1", version: int = 1, network: str = "osm:net-1",
                  key=None, valid_days: float = 30.0, n_origins: int = 5, now=None, name: str | None = None) -> Path:
    """Write a schedule file through the real payload and container code; returns its path."""
    from pipeline.plan.vehicle_file import closed_form_payload

    body, kind, n = closed_form_payload(sample_rows(n_origins))
    fields = {"vehicle_id": vehicle, "network_fingerprint": network, "problem": "expected", "energy": "mean",
              "n_origins": n, "kind": kind, "version": version}
    out = Path(folder) / (name or f"{vehicle}.v{version}.kerb")
    carfile.write(out, carfile.build(fields, body, key, valid_days, now=now))
    return out


def split_file(data: bytes) -> tuple[dict, bytes]:
    nl = data.index(b"\n", len(carfile.MAGIC))
    return json.loads(data[len(carfile.MAGIC):nl]), data[nl + 1:]


def join_file(header: dict, payload: bytes, redigest: bool = True) -> bytes:
    if redigest:
        header["payload_sha256"] = hashlib.sha256(payload).hexdigest()
        header["payload_bytes"] = len(payload)
        header["header_sha256"] = carfile.header_digest(header)
    return carfile.MAGIC + json.dumps(header, sort_keys=True, separators=(",", ":")).encode() + b"\n" + payload


def forge_all_electric(data: bytes) -> bytes:
    """The issue's forgery: every a = -1, c = 1e-9 (x = 1 everywhere), digests recomputed."""
    h, payload = split_file(data)
    body = zlib.decompress(payload)
    n = int.from_bytes(body[:4], "little")
    m = (len(body) - 4 - n) // 16
    body = body[:4 + n] + struct.pack(f"<{m}d", *([-1.0] * m)) + struct.pack(f"<{m}d", *([1e-9] * m))
    h["uncompressed_bytes"] = len(body)
    return join_file(h, zlib.compress(body))


def _mutate_header(h: dict, rng: random.Random) -> None:
    k = rng.choice(sorted(h))
    v = h[k]
    choices = [None, True, 0, -1, 1, 48, 2 ** 70, 1e308, "x", "", "a" * 300, [], {}, [[[[1]]]], "\n"]
    if isinstance(v, int) and not isinstance(v, bool):
        choices += [v + 1, v - 1, v * 2]
    if isinstance(v, str):
        choices += [v + "x", v[:-1], v.upper(), "2000-01-01T00:00:00+00:00", "2999-01-01T00:00:00+00:00"]
    if rng.random() < 0.1:
        del h[k]
    else:
        h[k] = rng.choice(choices)
    if rng.random() < 0.1:
        h[f"extra{rng.randrange(9)}"] = rng.choice(choices)


def _mutate_body(body: bytes, rng: random.Random) -> bytes:
    b = bytearray(body)
    op = rng.randrange(5)
    if op == 0 and len(b) > 8:  # one float changed (a value edit)
        i = 4 + int.from_bytes(b[:4], "little")
        i += 8 * rng.randrange(max(1, (len(b) - i) // 8))
        b[i:i + 8] = struct.pack("<d", rng.choice([1.0, 0.0, -1e308, float("nan"), float("inf"), 1e-300]))
    elif op == 1:  # the index edited
        n = int.from_bytes(b[:4], "little")
        idx = b[4:4 + n].replace(b'"hours":24', rng.choice([b'"hours":48', b'"hours":"x"', b'"hours":[]']))
        idx = idx.replace(b'"origins":[', rng.choice([b'"origins":[1,', b'"origins":["s0",', b'"origins":[[],']))
        b = bytearray(struct.pack("<I", len(idx)) + idx + b[4 + n:])
    elif op == 2:  # the length prefix
        b[:4] = struct.pack("<I", rng.choice([0, 1, len(b), 2 ** 32 - 1, rng.randrange(len(b) + 1)]))
    elif op == 3 and b:  # bytes cut or added
        b = b[:rng.randrange(len(b))] if rng.random() < 0.5 else b + bytes(rng.randrange(1, 64))
    else:
        for _ in range(rng.randrange(1, 4)):
            b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
    return bytes(b)


def mutate(data: bytes, rng: random.Random) -> bytes:
    """One attacker's edit of a signed file, re-digested (never equal to ``data``)."""
    while True:
        h, payload = split_file(data)
        r = rng.random()
        if r < 0.35:
            _mutate_header(h, rng)
            out = join_file(h, payload, redigest=rng.random() < 0.5)
            if rng.random() < 0.5:
                try:
                    h["header_sha256"] = carfile.header_digest(h)
                    out = join_file(h, payload, redigest=False)
                except (TypeError, ValueError):
                    pass
        elif r < 0.75:
            body = _mutate_body(zlib.decompress(payload), rng)
            h["uncompressed_bytes"] = len(body)
            out = join_file(h, zlib.compress(body))
        elif r < 0.85:  # signature replaced by a random or another file's signature
            h["signature"] = base64.b64encode(rng.randbytes(64)).decode() if rng.random() < 0.7 else None
            out = join_file(h, payload)
        else:  # raw bytes anywhere
            b = bytearray(data)
            for _ in range(rng.randrange(1, 6)):
                b[rng.randrange(len(b))] = rng.randrange(256)
            out = bytes(b)
        if out != data:
            return out


def fuzz_loader(data: bytes, public_key, folder: Path, n: int, seed: int = 0) -> dict:
    """Load ``n`` mutations of ``data`` with the car's key; count accepted / refused / crashed."""
    from pipeline.vehicle import ScheduleFileError, VehicleSchedule

    rng = random.Random(seed)
    p = Path(folder) / "fuzz.kerb"
    out = {"files": n, "accepted": 0, "refused": 0, "tracebacks": 0, "reasons": {}, "crashes": []}
    for _ in range(n):
        p.write_bytes(mutate(data, rng))
        try:
            VehicleSchedule.load(p, public_key)
            out["accepted"] += 1
        except ScheduleFileError as e:
            out["refused"] += 1
            reason = str(e).split(": ", 1)[-1].split(" (")[0][:48]
            out["reasons"][reason] = out["reasons"].get(reason, 0) + 1
        except Exception as e:  # noqa: BLE001 - exactly what the fuzz is looking for
            out["tracebacks"] += 1
            out["crashes"].append(f"{type(e).__name__}: {e}"[:200])
    return out


def write_gzip_bomb(path: Path, inflated_bytes: int, line: bytes = b"") -> Path:
    """A ``.gz`` of ``line`` then zeros without a newline, inflating to ``inflated_bytes``."""
    block = b"A" * (1 << 20)
    with gzip.open(path, "wb", compresslevel=9) as f:
        f.write(line)
        left = inflated_bytes - len(line)
        while left > 0:
            f.write(block[:min(left, len(block))])
            left -= len(block)
    return path


def write_wide_header(path: Path, columns: int = 1_000_000) -> Path:
    """A CSV whose header has ``columns`` columns, then one ordinary row."""
    path.write_bytes(b",".join(b"c%d" % i for i in range(columns)) + b"\n1,2,3\n")
    return path


def write_long_line(path: Path, good: bytes, line_bytes: int) -> Path:
    """``good`` (a valid file's text) with one line of ``line_bytes`` bytes in the middle of its rows
    (after the header and the first half of the rows: line ``2 + n_rows // 2``)."""
    lines = good.rstrip(b"\n").split(b"\n")
    k = 1 + (len(lines) - 1) // 2
    with open(path, "wb") as f:
        f.write(b"\n".join(lines[:k]) + b"\n")
        f.write(b"9" * line_bytes + b"\n")
        f.write(b"\n".join(lines[k:]) + b"\n")
    return path
