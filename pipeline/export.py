"""Export stage: a vehicle's schedules -> one self-describing, checksummed, compact file.

Layout and loader in :mod:`pipeline.vehicle` (standard library only). The file is written to
a temporary name beside the target and renamed, so a reader never sees half a file.
"""

from __future__ import annotations

import hashlib
import json
import os
import struct
import zlib
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from pipeline.db import stage_run, table_exists
from pipeline.errors import KerbError
from pipeline.vehicle import MAGIC, SCHEMA_VERSION, header_digest

HOURS = 24


def network_fingerprint(con) -> str:
    """``network_meta['fingerprint']`` as the network stage stored it, else computed the same way."""
    if table_exists(con, "network_meta"):
        row = con.execute("SELECT value FROM network_meta WHERE key = 'fingerprint'").fetchone()
        if row and row[0]:
            return str(row[0])
    if not table_exists(con, "segments"):
        return hashlib.sha256(b"").hexdigest()
    from pipeline.network import network_fingerprint as from_segments

    return from_segments(con)


def _payload(rows: list, sections: dict[str, bytes] | None = None) -> tuple[bytes, str, int]:
    origins = sorted({r[0] for r in rows})
    pos = {s: k for k, s in enumerate(origins)}
    m = len(origins) * HOURS
    kind = "closed_form"  # every problem's x_i(E) is clamp((E - a)/c, 0, 1)
    seen = np.zeros(m, dtype=bool)
    a = np.zeros(m)
    c = np.zeros(m)
    for s, h, av, cv in rows:
        if av is None or cv is None:
            raise KerbError(f"schedules: origin {s} hour {h} has no a_kwh/e_kwh (rerun `kerb plan`)")
        k = pos[s] * HOURS + h
        a[k], c[k], seen[k] = av, cv, True
    arrays = a.astype("<f8").tobytes() + c.astype("<f8").tobytes()
    if not seen.all():
        raise KerbError(f"schedules incomplete: {int((~seen).sum())} origin×hour rows missing (rerun `kerb plan`)")
    idx = {"origins": origins, "hours": HOURS, "kind": kind}
    if sections:  # car-side sections (#18: geometry), appended after the arrays in this order
        idx["sections"] = [[name, len(b)] for name, b in sections.items()]
    index = json.dumps(idx, separators=(",", ":")).encode()
    body = struct.pack("<I", len(index)) + index + arrays + b"".join((sections or {}).values())
    return zlib.compress(body, 9), kind, len(origins)


def export_vehicle(con, vehicle: str, out: str | os.PathLike, problem: str | None = None) -> dict:
    """Write the schedule file of ``vehicle``.

    Parameters
    ----------
    con : duckdb.DuckDBPyConnection
    vehicle : str
    out : path
    problem : str, optional
        Needed only when the vehicle has schedules for more than one problem.

    Returns
    -------
    dict
        Path, size in bytes, origins, problem, fingerprint, payload SHA-256.
    """
    probs = [p for (p,) in con.execute(
        "SELECT DISTINCT problem FROM schedules WHERE vehicle_id = ? ORDER BY 1", [vehicle]).fetchall()]
    if not probs:
        raise KerbError(f"vehicle {vehicle!r}: no schedules (run `kerb plan --vehicle {vehicle}` first)")
    if problem is None:
        if len(probs) > 1:
            raise KerbError(f"vehicle {vehicle!r} has schedules for {', '.join(probs)}: choose one with --problem")
        problem = probs[0]
    elif problem not in probs:
        raise KerbError(f"vehicle {vehicle!r}: no schedules for problem {problem!r} (have {', '.join(probs)})")
    out = Path(out)
    with stage_run(con, "export", {"vehicle": vehicle, "problem": problem, "out": str(out)}) as rec:
        rows = con.execute(
            "SELECT origin_segment_id, hour, a_kwh, e_kwh FROM schedules "
            "WHERE vehicle_id = ? AND problem = ?", [vehicle, problem]).fetchall()
        energy = con.execute("SELECT any_value(energy) FROM schedules WHERE vehicle_id = ? AND problem = ?",
                             [vehicle, problem]).fetchone()[0]
        # -- #18 hook: the geometry the car locates itself on (plan's segments + successors) --
        from pipeline.car.geometry import encode as encode_geometry

        geometry = encode_geometry(con, {r[0] for r in rows}) if table_exists(con, "segments") else None
        payload, kind, n_origins = _payload(rows, {"geometry": geometry} if geometry else None)
        header = {
            "format": "kerb-vehicle-schedule", "schema_version": SCHEMA_VERSION, "vehicle_id": vehicle,
            "network_fingerprint": network_fingerprint(con), "problem": problem, "energy": energy or "mean",
            "created_at": datetime.now(timezone.utc).isoformat(timespec="seconds"), "hours": HOURS,
            "n_origins": n_origins, "kind": kind, "compression": "zlib", "payload_bytes": len(payload),
            "payload_sha256": hashlib.sha256(payload).hexdigest(),
            "x_formula": "x = 1 if c <= 0 else clamp((E - a) / c, 0, 1)",
        }
        header["header_sha256"] = header_digest(header)
        data = MAGIC + json.dumps(header, sort_keys=True, separators=(",", ":")).encode() + b"\n" + payload
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
        try:
            tmp.write_bytes(data)
            os.replace(tmp, out)
        finally:
            if tmp.exists():
                tmp.unlink()
        rec.rows_in = len(rows)
        rec.rows_out = 1
        rec.message = f"{out}: {len(data)} bytes, {n_origins} origins"
    return {"path": str(out), "bytes": len(data), "vehicle": vehicle, "problem": problem, "origins": n_origins,
            "rows": len(rows), "network_fingerprint": header["network_fingerprint"],
            "payload_sha256": header["payload_sha256"], "geometry_bytes": len(geometry or b"")}
