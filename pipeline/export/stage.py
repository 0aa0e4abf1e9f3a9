"""Export stage: a vehicle's policy -> one self-describing, signed, compact file (``kerb export``).

The file's content is the plan's (:mod:`pipeline.plan.vehicle_file`: the adaptive ``trie_policy``
planned from the vehicle's tables, or the ``closed_form`` rows of ``kerb plan``); this stage adds
what makes it a delivery: the vehicle's next version number, the signing key, the
``export_versions`` row and the ``runs`` row, in one stage run.
"""

from __future__ import annotations

import json
import os
from datetime import datetime, timezone
from pathlib import Path

from pipeline import carfile
from pipeline.db import db_files, stage_run
from pipeline.errors import KerbError
from pipeline.keys import load_private_key
from pipeline.network import stored_fingerprint
from pipeline.plan.knowledge import from_tables
from pipeline.plan.vehicle_file import (DEFAULT_BUDGET_KWH, POLICY, check_budget, closed_form_payload,
                                        export_knowledge, geometry_sections)
from pipeline.safeio import check_id, check_target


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
                   valid_days: float = 30.0, budget_kwh: float = DEFAULT_BUDGET_KWH, knowledge=None) -> dict:
    """Write the schedule file of ``vehicle``.

    Parameters
    ----------
    con : duckdb.DuckDBPyConnection
    vehicle : str
    out : path
    problem : str, optional
        ``policy`` (default): the adaptive policy planned from the vehicle's tables;
        ``expected``/``robust``/``flow``: the ``schedules`` rows ``kerb plan`` stored.
    key : path or Ed25519PrivateKey, optional
        The signing key (``kerb keys init``); unsigned when None (the car refuses such a file).
    valid_days : float
        The file's expiry, in days from now.
    budget_kwh : float
        The trip's EV budget written into the header (the car's runtime default).

    knowledge : pipeline.plan.knowledge.PlanKnowledge, optional
        For ``policy``: ``from_tables(con, vehicle)`` already built (the nightly builds it on
        its Dask workers); built here when None.

    Returns
    -------
    dict
        Path, size in bytes, origins, problem, fingerprint, payload SHA-256, version, key id.
    """
    check_id(vehicle, "--vehicle")
    check_budget(budget_kwh)
    protect = db_files(con)
    check_target(out, protect, owned_magic=carfile.MAGIC)
    if key is not None and not hasattr(key, "sign"):
        key = load_private_key(key)
    if problem is None or problem == POLICY:
        with stage_run(con, "export", {"vehicle": vehicle, "problem": POLICY, "out": str(out)}) as rec:
            version = _next_version(con, vehicle, Path(out))
            k = knowledge if knowledge is not None else from_tables(con, vehicle)
            res = export_knowledge(con, k, out, key, valid_days, version, protect, budget_kwh)
            con.execute("INSERT OR REPLACE INTO export_versions (vehicle_id, export_version, key_id, exported_at) "
                        "VALUES (?, ?, ?, ?)", [vehicle, version, res["key_id"], datetime.now(timezone.utc)])
            rec.rows_in, rec.rows_out = res["nodes"] + res["fallback_segments"], 1
            rec.message = f"{out}: {res['bytes']} bytes, {res['nodes']} trie nodes, {res['fallback_segments']} fallback"
        return res
    probs = [p for (p,) in con.execute(
        "SELECT DISTINCT problem FROM schedules WHERE vehicle_id = ? ORDER BY 1", [vehicle]).fetchall()]
    if not probs:
        raise KerbError(f"vehicle {vehicle!r}: no schedules (run `kerb plan --vehicle {vehicle}` first)")
    if problem not in probs:
        raise KerbError(f"vehicle {vehicle!r}: no schedules for problem {problem!r} (have {', '.join(probs)})")
    out = Path(out)
    with stage_run(con, "export", {"vehicle": vehicle, "problem": problem, "out": str(out)}) as rec:
        rows = con.execute(
            "SELECT origin_segment_id, hour, a_kwh, e_kwh FROM schedules "
            "WHERE vehicle_id = ? AND problem = ?", [vehicle, problem]).fetchall()
        energy = con.execute("SELECT any_value(energy) FROM schedules WHERE vehicle_id = ? AND problem = ?",
                             [vehicle, problem]).fetchone()[0]
        sections = geometry_sections(con, {r[0] for r in rows})
        body, kind, n_origins = closed_form_payload(rows, sections)
        version = _next_version(con, vehicle, out)
        fields = {
            "vehicle_id": vehicle, "network_fingerprint": stored_fingerprint(con), "problem": problem,
            "energy": energy or "mean", "n_origins": n_origins, "kind": kind, "version": version,
            "x_formula": "x = 1 if c <= 0 else clamp((E - a) / c, 0, 1)", "budget_kwh": check_budget(budget_kwh),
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
            "signed": header["key_id"] is not None, "expires_at": header["expires_at"], "budget_kwh": budget_kwh,
            "geometry_bytes": len((sections or {}).get("geometry", b""))}
