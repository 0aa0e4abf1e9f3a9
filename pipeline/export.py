"""Export stage: a vehicle's schedules -> one self-describing, signed, compact file.

The container (signed header, version, expiry, safe write) is :mod:`pipeline.carfile`'s, the
payload loader :mod:`pipeline.vehicle`. The file goes to a ``mkstemp`` name beside the target
and is renamed, so a reader never sees half a file; the target must be an older export (never
the database, a device, a FIFO, a symlink or a file kerb did not write).
"""

from __future__ import annotations

import hashlib
import json
import os
import struct
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from pipeline.db import db_files, stage_run, table_exists
from pipeline.errors import KerbError
from pipeline import carfile
from pipeline.safeio import check_id, check_target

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


def _payload(rows: list) -> tuple[bytes, str, int]:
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
    index = json.dumps({"origins": origins, "hours": HOURS, "kind": kind}, separators=(",", ":")).encode()
    body = struct.pack("<I", len(index)) + index + arrays
    return body, kind, len(origins)


def _next_version(con, vehicle: str, out: Path) -> int:
    """One more than both the stored version and the version of the file being replaced."""
    row = con.execute("SELECT export_version FROM export_versions WHERE vehicle_id = ?", [vehicle]).fetchone()
    v = (row[0] if row else 0) + 1
    try:  # a file written by a run whose commit was lost must not get its version reused
        f, _ = carfile.open_regular(out)
        with f:
            v = max(v, carfile.read_header(f, out)["version"] + 1)
    except (carfile.ScheduleFileError, carfile.UnsafePathError):
        pass
    return v


def export_vehicle(con, vehicle: str, out: str | os.PathLike, problem: str | None = None, key=None,
                   valid_days: float = 30.0) -> dict:
    """Write the schedule file of ``vehicle``.

    Parameters
    ----------
    con : duckdb.DuckDBPyConnection
    vehicle : str
    out : path
    problem : str, optional
        Needed only when the vehicle has schedules for more than one problem.
    key : path or Ed25519PrivateKey, optional
        The signing key (``kerb keys init``); unsigned when None (the car refuses such a file).
    valid_days : float
        The file's expiry, in days from now.

    Returns
    -------
    dict
        Path, size in bytes, origins, problem, fingerprint, payload SHA-256, version, key id.
    """
    check_id(vehicle, "--vehicle")
    protect = db_files(con)
    check_target(out, protect, owned_magic=carfile.MAGIC)
    if key is not None and not hasattr(key, "sign"):
        from pipeline.keys import load_private_key

        key = load_private_key(key)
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
        body, kind, n_origins = _payload(rows)
        version = _next_version(con, vehicle, out)
        fields = {
            "vehicle_id": vehicle, "network_fingerprint": network_fingerprint(con), "problem": problem,
            "energy": energy or "mean", "n_origins": n_origins, "kind": kind, "version": version,
            "x_formula": "x = 1 if c <= 0 else clamp((E - a) / c, 0, 1)",
        }
        data = carfile.build(fields, body, key, valid_days)
        header = json.loads(data[len(carfile.MAGIC):data.index(b"\n", len(carfile.MAGIC))])
        con.execute("INSERT OR REPLACE INTO export_versions (vehicle_id, export_version, key_id, exported_at) "
                    "VALUES (?, ?, ?, ?)", [vehicle, version, header["key_id"], datetime.now(timezone.utc)])
        carfile.write(out, data, protect)
        rec.rows_in = len(rows)
        rec.rows_out = 1
        rec.message = f"{out}: {len(data)} bytes, {n_origins} origins"
    return {"path": str(out), "bytes": len(data), "vehicle": vehicle, "problem": problem, "origins": n_origins,
            "rows": len(rows), "network_fingerprint": header["network_fingerprint"],
            "payload_sha256": header["payload_sha256"], "version": version, "key_id": header["key_id"],
            "signed": header["key_id"] is not None, "expires_at": header["expires_at"]}
