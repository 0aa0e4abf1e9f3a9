"""Export stage: a vehicle's policy -> one self-describing, signed, compact file.

Two payload kinds (layout and loader in :mod:`pipeline.vehicle`):

* ``trie_policy`` (``--problem policy``, the default): the adaptive budget-safe policy of
  :mod:`pipeline.plan.policy`, planned here from the vehicle's tables by the planner's one
  builder (:func:`pipeline.plan.knowledge.from_tables`); the same function
  (:func:`export_knowledge`) writes the file that ``kerb validate`` replays as ``shipped``;
* ``closed_form`` (``--problem expected|robust|flow``): the ``schedules`` rows of ``kerb plan``.

Both carry the car's ``geometry`` section (#18, :mod:`pipeline.car.geometry`): the segments the
policy knows plus their successors, for the car's own map matching. In a ``trie_policy`` file
(layout 3, :mod:`pipeline.payload`) the trie, the fallback and the geometry name segments by
their index in one shared segment table (:mod:`pipeline.packing`); the thresholds are stored
exactly (the planner's upward-rounded codes, hourly profiles, lzma), so the file's decisions
are the planner's to the bit.

The container (signed header, version, expiry, safe write) is :mod:`pipeline.carfile`'s. The
file goes to a ``mkstemp`` name beside the target and is renamed, so a reader never sees half a
file; the target must be an older export (never the database, a device, a FIFO, a symlink or a
file kerb did not write).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import struct
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from pipeline.db import db_files, stage_run, table_exists
from pipeline.errors import KerbError
from pipeline import carfile
from pipeline.payload import BLOCKS, LAYOUT  # the blocks' reader, and its layout (3)
from pipeline.packing import encode_ids, encode_profiles, put_int, put_uint, table_order
from pipeline.safeio import check_id, check_target

HOURS = 24
#: The trip's EV budget written into the header when the caller states none (kWh): ``kerb
#: validate``'s default, the paper's 5 % of a 4.4 kWh pack. The car's runtime reads it.
DEFAULT_BUDGET_KWH = 0.22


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
    return _body({"origins": origins, "hours": HOURS, "kind": kind}, arrays, sections), kind, len(origins)


def _body(index: dict, arrays: bytes, sections: dict[str, bytes] | None) -> bytes:
    """Uncompressed payload: index length, index JSON, the kind's arrays, then the named sections."""
    if sections:  # car-side sections (#18: geometry), appended after the arrays in this order
        index = dict(index, sections=[[name, len(b)] for name, b in sections.items()])
    ij = json.dumps(index, separators=(",", ":")).encode()
    return struct.pack("<I", len(ij)) + ij + arrays + b"".join((sections or {}).values())


def _geometry(con, segments) -> dict[str, bytes] | None:
    """#18 hook: the geometry section of the segments a policy covers (+ successors), names inline."""
    if not table_exists(con, "segments"):
        return None
    from pipeline.car.geometry import encode as encode_geometry

    section = encode_geometry(con, segments)
    return {"geometry": section} if section else None


#: ``--problem`` of the adaptive policy (the default export).
POLICY = "policy"


def _uints(values) -> bytes:
    out = bytearray()
    for v in values:
        put_uint(out, int(v))
    return bytes(out)


def _seg_deltas(trie, pos: dict[str, int]) -> bytes:
    """Each node's segment index as a zigzag delta from its parent's (0 for a first node): the
    table is in way order, so a route's next segment is often a near index."""
    out = bytearray()
    for k, s in enumerate(trie.seg):
        p = trie.parent[k]
        put_int(out, pos[s] - (pos[trie.seg[p]] if p >= 0 else 0))
    return bytes(out)


def _cost_mode(policy) -> str:
    """``segment`` when c_n depends on the node's segment alone (the policy's rule): the block then
    holds one float32 per segment, at its first node; else ``node`` (one per node)."""
    seen: dict[str, float] = {}
    cost = policy.cost.astype("<f4")
    same = all(seen.setdefault(s, c) == c for s, c in zip(policy.trie.seg, cost.tolist()))
    return "segment" if same else "node"


def _node_costs(policy) -> np.ndarray:
    cost = policy.cost.astype("<f4")
    if _cost_mode(policy) == "node":
        return cost
    first = dict.fromkeys(policy.trie.seg)
    for k in range(len(cost) - 1, -1, -1):  # the first node of each segment, in node order
        first[policy.trie.seg[k]] = k
    return cost[sorted(first.values())]


def policy_payload(policy, geometry=None) -> tuple[bytes, str, int, dict[str, int]]:
    """The uncompressed ``trie_policy`` payload of a :class:`pipeline.plan.policy.Policy`, its kind,
    the number of segments in its table and each block's / section's uncompressed bytes.

    ``geometry`` is :func:`pipeline.car.geometry.collect`'s ``(ids, lines, successors)``: its
    segments join the one table every block refers to by index, and the section stores indices.
    """
    trie = policy.trie
    table = table_order(set(policy_segments(policy)) | set(geometry[0] if geometry else ()))
    pos = {s: k for k, s in enumerate(table)}
    n, m = len(trie.seg), len(policy.fb_segments)
    node = np.arange(n)
    up = np.where(np.asarray(trie.parent, dtype=np.int64) < 0, node + 1, node - np.asarray(trie.parent))
    blocks = {
        "segments": encode_ids(table),
        "node_seg": _seg_deltas(trie, pos), "node_up": _uints(up),
        "node_cost": _node_costs(policy).tobytes(),
        "node_count": _uints(np.minimum(np.round(np.asarray(trie.count, float)), 2**32 - 1)),
        "node_a": encode_profiles(policy.a_code, HOURS),
        "fb_seg": _uints(pos[s] for s in policy.fb_segments), "fb_cost": policy.fb_cost.astype("<f4").tobytes(),
        "fb_a": encode_profiles(policy.fb_code, HOURS)}
    index = {"kind": "trie_policy", "layout": LAYOUT, "hours": HOURS, "segments": len(table), "nodes": n,
             "fallback": m, "quantum_kwh": policy.quantum_kwh, "node_cost": _cost_mode(policy), "blocks": [[k, len(blocks[k])] for k in BLOCKS]}
    sections = None
    if geometry:
        from pipeline.car.geometry import encode_lines

        sections = {"geometry": encode_lines(*geometry, table=pos)}
    sizes = {k: len(b) for k, b in {**blocks, **(sections or {})}.items()}
    return _body(index, b"".join(blocks[k] for k in BLOCKS), sections), "trie_policy", len(table), sizes


def policy_segments(policy) -> list[str]:
    """Every segment a policy answers for (trie nodes and Markov fallback)."""
    return sorted(set(policy.trie.seg) | set(policy.fb_segments))


def export_knowledge(con, knowledge, out: str | os.PathLike, key=None, valid_days: float = 30.0,
                     version: int = 1, protect=(), budget_kwh: float = DEFAULT_BUDGET_KWH, **policy_options) -> dict:
    """Plan the adaptive policy from ``knowledge`` and write it to ``out`` (``trie_policy``).

    Parameters
    ----------
    con : duckdb.DuckDBPyConnection
        For the network fingerprint and the geometry.
    knowledge : pipeline.plan.knowledge.PlanKnowledge
    out : path
    key : Ed25519PrivateKey, optional
        Unsigned when None (``kerb validate`` re-reads its own file without a key).
    valid_days : float
    version : int
        The file's version (``export_vehicle`` passes the vehicle's next one).
    protect : sequence of str
        Paths the write must never replace (the database).
    budget_kwh : float
        The trip's EV budget, a header field the car's runtime uses.
    **policy_options
        Passed to :func:`pipeline.plan.policy.build_policy` (weight, cost, reserve_scale...).

    Returns
    -------
    dict
        Path, bytes, trie nodes, fallback segments, threshold quantum, the policy's parameters.
    """
    from pipeline.plan.policy import build_policy

    pol = build_policy(knowledge, **policy_options)
    geometry = None
    if table_exists(con, "segments"):
        from pipeline.car.geometry import collect

        geometry = collect(con, policy_segments(pol))
    body, kind, n_seg, sizes = policy_payload(pol, geometry)
    fields = {"vehicle_id": knowledge.vehicle, "network_fingerprint": network_fingerprint(con), "problem": POLICY,
              "energy": pol.params["cost"], "n_origins": n_seg, "kind": kind, "version": version,
              "x_formula": "x = 1 if c <= 0 else clamp((E - a) / c, 0, 1)",
              "n_nodes": len(pol.trie.seg), "n_fallback": len(pol.fb_segments), "policy": pol.params,
              "quantum_kwh": pol.quantum_kwh, "budget_kwh": _check_budget(budget_kwh)}
    data = carfile.build(fields, body, key, valid_days)
    header = json.loads(data[len(carfile.MAGIC):data.index(b"\n", len(carfile.MAGIC))])
    carfile.write(out, data, protect)
    return {"path": str(out), "bytes": len(data), "vehicle": knowledge.vehicle, "problem": POLICY, "kind": kind,
            "segments": n_seg, "nodes": len(pol.trie.seg), "fallback_segments": len(pol.fb_segments),
            "quantum_kwh": pol.quantum_kwh, "policy": pol.params, "payload_bytes": header["payload_bytes"],
            "network_fingerprint": header["network_fingerprint"], "payload_sha256": header["payload_sha256"],
            "version": version, "key_id": header["key_id"], "signed": header["key_id"] is not None,
            "expires_at": header["expires_at"], "payload_uncompressed_bytes": len(body), "budget_kwh": budget_kwh,
            "geometry_bytes": sizes.get("geometry", 0), "geometry_segments": len(geometry[0]) if geometry else 0,
            "block_bytes": sizes}


def _check_budget(budget_kwh) -> float:
    if isinstance(budget_kwh, bool) or not isinstance(budget_kwh, (int, float)) or not math.isfinite(budget_kwh) \
            or budget_kwh < 0:
        raise KerbError(f"--budget-kwh must be a non-negative number of kWh, got {budget_kwh!r}")
    return float(budget_kwh)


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
    _check_budget(budget_kwh)
    protect = db_files(con)
    check_target(out, protect, owned_magic=carfile.MAGIC)
    if key is not None and not hasattr(key, "sign"):
        from pipeline.keys import load_private_key

        key = load_private_key(key)
    if problem is None or problem == POLICY:
        from pipeline.plan.knowledge import from_tables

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
        sections = _geometry(con, {r[0] for r in rows})
        body, kind, n_origins = _payload(rows, sections)
        version = _next_version(con, vehicle, out)
        fields = {
            "vehicle_id": vehicle, "network_fingerprint": network_fingerprint(con), "problem": problem,
            "energy": energy or "mean", "n_origins": n_origins, "kind": kind, "version": version,
            "x_formula": "x = 1 if c <= 0 else clamp((E - a) / c, 0, 1)", "budget_kwh": _check_budget(budget_kwh),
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
