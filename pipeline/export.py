"""Export stage: a vehicle's policy -> one self-describing, checksummed, compact file.

Two payload kinds (layout and loader in :mod:`pipeline.vehicle`, standard library only):

* ``trie_policy`` (``--problem policy``, the default): the adaptive budget-safe policy of
  :mod:`pipeline.plan.policy`, planned here from the vehicle's tables by the planner's one
  builder (:func:`pipeline.plan.knowledge.from_tables`); the same function
  (:func:`export_knowledge`) writes the file that ``kerb validate`` replays as ``shipped``;
* ``closed_form`` (``--problem expected|robust|flow``): the ``schedules`` rows of ``kerb plan``.

The file is written to a temporary name beside the target and renamed, so a reader never sees
half a file.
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
    return zlib.compress(body, 9), kind, len(origins)


#: ``--problem`` of the adaptive policy (the default export).
POLICY = "policy"


def policy_payload(policy) -> tuple[bytes, str, int]:
    """The ``trie_policy`` payload of a :class:`pipeline.plan.policy.Policy` (zlib), its kind and
    the number of segments it knows."""
    trie = policy.trie
    segments = sorted(set(trie.seg) | set(policy.fb_segments))
    pos = {s: k for k, s in enumerate(segments)}
    n, m = len(trie.seg), len(policy.fb_segments)
    node = np.arange(n)
    up = np.where(np.asarray(trie.parent, dtype=np.int64) < 0, node + 1, node - np.asarray(trie.parent))
    index = {"kind": "trie_policy", "hours": HOURS, "segments": segments, "nodes": n, "fallback": m,
             "quantum_kwh": policy.quantum_kwh}
    ij = json.dumps(index, separators=(",", ":")).encode()
    arrays = b"".join([
        np.array([pos[s] for s in trie.seg], dtype="<u4").tobytes(), up.astype("<u4").tobytes(),
        policy.cost.astype("<f4").tobytes(),
        np.minimum(np.round(np.asarray(trie.count, float)), 2**32 - 1).astype("<u4").tobytes(),
        policy.a_code.astype("<u2").tobytes(),
        np.array([pos[s] for s in policy.fb_segments], dtype="<u4").tobytes(),
        policy.fb_cost.astype("<f4").tobytes(), policy.fb_code.astype("<u2").tobytes()])
    return zlib.compress(struct.pack("<I", len(ij)) + ij + arrays, 9), "trie_policy", len(segments)


def _write(out: Path, header: dict, payload: bytes) -> int:
    """Header digest, then the file under a temporary name, renamed into place; bytes written."""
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
    return len(data)


def _header(con, vehicle: str, problem: str, energy: str, kind: str, n_origins: int, payload: bytes) -> dict:
    return {
        "format": "kerb-vehicle-schedule", "schema_version": SCHEMA_VERSION, "vehicle_id": vehicle,
        "network_fingerprint": network_fingerprint(con), "problem": problem, "energy": energy,
        "created_at": datetime.now(timezone.utc).isoformat(timespec="seconds"), "hours": HOURS,
        "n_origins": n_origins, "kind": kind, "compression": "zlib", "payload_bytes": len(payload),
        "payload_sha256": hashlib.sha256(payload).hexdigest(),
        "x_formula": "x = 1 if c <= 0 else clamp((E - a) / c, 0, 1)",
    }


def export_knowledge(con, knowledge, out: str | os.PathLike, **policy_options) -> dict:
    """Plan the adaptive policy from ``knowledge`` and write it to ``out`` (``trie_policy``).

    Parameters
    ----------
    con : duckdb.DuckDBPyConnection
        For the network fingerprint.
    knowledge : pipeline.plan.knowledge.PlanKnowledge
    out : path
    **policy_options
        Passed to :func:`pipeline.plan.policy.build_policy` (weight, cost, reserve_scale...).

    Returns
    -------
    dict
        Path, bytes, trie nodes, fallback segments, threshold quantum, the policy's parameters.
    """
    from pipeline.plan.policy import build_policy

    pol = build_policy(knowledge, **policy_options)
    payload, kind, n_seg = policy_payload(pol)
    header = _header(con, knowledge.vehicle, POLICY, pol.params["cost"], kind, n_seg, payload)
    header.update({"n_nodes": len(pol.trie.seg), "n_fallback": len(pol.fb_segments),
                   "policy": pol.params, "quantum_kwh": pol.quantum_kwh})
    size = _write(Path(out), header, payload)
    return {"path": str(out), "bytes": size, "vehicle": knowledge.vehicle, "problem": POLICY, "kind": kind,
            "segments": n_seg, "nodes": len(pol.trie.seg), "fallback_segments": len(pol.fb_segments),
            "quantum_kwh": pol.quantum_kwh, "policy": pol.params, "payload_bytes": len(payload),
            "network_fingerprint": header["network_fingerprint"], "payload_sha256": header["payload_sha256"]}


def export_vehicle(con, vehicle: str, out: str | os.PathLike, problem: str | None = None) -> dict:
    """Write the schedule file of ``vehicle``.

    Parameters
    ----------
    con : duckdb.DuckDBPyConnection
    vehicle : str
    out : path
    problem : str, optional
        ``policy`` (default): the adaptive policy planned from the vehicle's tables;
        ``expected``/``robust``/``flow``: the ``schedules`` rows ``kerb plan`` stored.

    Returns
    -------
    dict
        Path, size in bytes, origins, problem, fingerprint, payload SHA-256.
    """
    if problem is None or problem == POLICY:
        from pipeline.plan.knowledge import from_tables

        with stage_run(con, "export", {"vehicle": vehicle, "problem": POLICY, "out": str(out)}) as rec:
            res = export_knowledge(con, from_tables(con, vehicle), out)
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
        payload, kind, n_origins = _payload(rows)
        header = _header(con, vehicle, problem, energy or "mean", kind, n_origins, payload)
        size = _write(out, header, payload)
        rec.rows_in = len(rows)
        rec.rows_out = 1
        rec.message = f"{out}: {size} bytes, {n_origins} origins"
    return {"path": str(out), "bytes": size, "vehicle": vehicle, "problem": problem, "origins": n_origins,
            "rows": len(rows), "network_fingerprint": header["network_fingerprint"],
            "payload_sha256": header["payload_sha256"]}
