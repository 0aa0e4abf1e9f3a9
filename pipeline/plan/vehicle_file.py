"""A vehicle's plan as the car's file: payload, header fields and the signed container written.

Two payload kinds (layout and reader in :mod:`pipeline.vehicle_payload`, the car's loader :mod:`pipeline.vehicle`):

* ``trie_policy`` (``--problem policy``, the default): the adaptive budget-safe policy of
  :mod:`pipeline.plan.policy`, planned from the vehicle's knowledge; the same function
  (:func:`export_knowledge`) writes the export stage's file (:mod:`pipeline.export.stage`) and the
  file that ``kerb validate`` replays as ``shipped``: validation checks what would be shipped;
* ``closed_form`` (``--problem expected|robust|flow``): the ``schedules`` rows of ``kerb plan``
  (:func:`closed_form_payload`).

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

import json
import math
import os
import struct
from dataclasses import dataclass

import numpy as np

from pipeline import carfile
from pipeline.car.geometry import collect, encode, encode_lines
from pipeline.carfile import HOURS
from pipeline.db import table_exists
from pipeline.errors import KerbError
from pipeline.network import stored_fingerprint
from pipeline.packing import encode_ids, encode_profiles, put_int, put_uint, table_order
from pipeline.payload import BLOCKS, LAYOUT  # the blocks' reader, and its layout (3)
from pipeline.plan.policy import build_policy
from pipeline.vehicle import EV_MIN_SPEED_MS, valid_min_speed

#: The trip's EV budget written into the header when the caller states none (kWh): ``kerb
#: validate``'s default, the paper's 5 % of a 4.4 kWh pack. The car's runtime reads it.
DEFAULT_BUDGET_KWH = 0.22


def closed_form_payload(rows: list, sections: dict[str, bytes] | None = None) -> tuple[bytes, str, int]:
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


def geometry_sections(con, segments) -> dict[str, bytes] | None:
    """#18 hook: the geometry section of the segments a policy covers (+ successors), names inline."""
    if not table_exists(con, "segments"):
        return None
    section = encode(con, segments)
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


def policy_payload(policy, geometry=None, ev_min_speed_ms: float = EV_MIN_SPEED_MS) -> tuple[bytes, str, int, dict[str, int]]:
    """The uncompressed ``trie_policy`` payload of a :class:`pipeline.plan.policy.Policy`, its kind,
    the number of segments in its table and each block's / section's uncompressed bytes.

    ``geometry`` is :func:`pipeline.car.geometry.collect`'s ``(ids, lines, successors)``: its
    segments join the one table every block refers to by index, and the section stores indices.
    ``ev_min_speed_ms``: the car drives petrol below this speed (:func:`pipeline.vehicle.electric_now`).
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
             "fallback": m, "quantum_kwh": policy.quantum_kwh, "node_cost": _cost_mode(policy),
             "ev_min_speed_ms": float(ev_min_speed_ms), "blocks": [[k, len(blocks[k])] for k in BLOCKS]}
    sections = None
    if geometry:
        sections = {"geometry": encode_lines(*geometry, table=pos)}
    sizes = {k: len(b) for k, b in {**blocks, **(sections or {})}.items()}
    return _body(index, b"".join(blocks[k] for k in BLOCKS), sections), "trie_policy", len(table), sizes


def policy_segments(policy) -> list[str]:
    """Every segment a policy answers for (trie nodes and Markov fallback)."""
    return sorted(set(policy.trie.seg) | set(policy.fb_segments))


@dataclass
class PreparedPolicy:
    """The adaptive policy planned from a vehicle's knowledge and its uncompressed payload: all of
    :func:`export_knowledge` but the header, the signature and the write (the nightly builds it on
    a Dask worker, :mod:`pipeline.nightly.cluster_export`; the writer signs and writes it)."""

    vehicle: str
    policy: object          # pipeline.plan.policy.Policy
    geometry: tuple | None  # pipeline.car.geometry.collect's (ids, lines, successors)
    body: bytes
    kind: str
    n_segments: int
    sizes: dict
    ev_min_speed_ms: float


def prepare_policy(con, knowledge, ev_min_speed_ms: float = EV_MIN_SPEED_MS, **policy_options) -> PreparedPolicy:
    """Plan the policy from ``knowledge`` and build its payload (``con``: the segments' geometry).

    ``**policy_options`` go to :func:`pipeline.plan.policy.build_policy`.
    """
    if not valid_min_speed(ev_min_speed_ms):
        raise KerbError(f"ev_min_speed_ms must be a speed in [0, 100) m/s, got {ev_min_speed_ms!r}")
    # the threshold floor keeps a stop's electric idling only for a car that idles electric
    policy_options.setdefault("floor_wait", not ev_min_speed_ms > 0)
    pol = build_policy(knowledge, **policy_options)
    geometry = None
    if table_exists(con, "segments"):
        geometry = collect(con, policy_segments(pol))
    body, kind, n_seg, sizes = policy_payload(pol, geometry, ev_min_speed_ms)
    return PreparedPolicy(knowledge.vehicle, pol, geometry, body, kind, n_seg, sizes, float(ev_min_speed_ms))


def export_knowledge(con, knowledge, out: str | os.PathLike, key=None, valid_days: float = 30.0,
                     version: int = 1, protect=(), budget_kwh: float = DEFAULT_BUDGET_KWH,
                     ev_min_speed_ms: float = EV_MIN_SPEED_MS, **policy_options) -> dict:
    """Plan the adaptive policy from ``knowledge`` and write it to ``out`` (``trie_policy``).

    Parameters
    ----------
    con : duckdb.DuckDBPyConnection
        For the network fingerprint and the geometry.
    knowledge : pipeline.plan.knowledge.PlanKnowledge or PreparedPolicy
        A :class:`PreparedPolicy` is written as it is (``ev_min_speed_ms`` and
        ``policy_options`` were applied when it was prepared).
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
    ev_min_speed_ms : float
        Execution: below this speed the car drives petrol even on an electric stretch (0: never).
    **policy_options
        Passed to :func:`pipeline.plan.policy.build_policy` (weight, cost, reserve_scale...).

    Returns
    -------
    dict
        Path, bytes, trie nodes, fallback segments, threshold quantum, the policy's parameters.
    """
    prep = knowledge if isinstance(knowledge, PreparedPolicy) else prepare_policy(con, knowledge, ev_min_speed_ms,
                                                                                 **policy_options)
    pol, geometry, body, kind, n_seg, sizes = prep.policy, prep.geometry, prep.body, prep.kind, prep.n_segments, prep.sizes
    ev_min_speed_ms = prep.ev_min_speed_ms
    fields = {"vehicle_id": prep.vehicle, "network_fingerprint": stored_fingerprint(con), "problem": POLICY,
              "energy": pol.params["cost"], "n_origins": n_seg, "kind": kind, "version": version,
              "x_formula": "x = 1 if c <= 0 else clamp((E - a) / c, 0, 1)",
              "n_nodes": len(pol.trie.seg), "n_fallback": len(pol.fb_segments), "policy": pol.params,
              "quantum_kwh": pol.quantum_kwh, "budget_kwh": check_budget(budget_kwh),
              "execution": {"head_first": True, "ev_min_speed_ms": float(ev_min_speed_ms)}}
    data = carfile.build(fields, body, key, valid_days)
    header = json.loads(data[len(carfile.MAGIC):data.index(b"\n", len(carfile.MAGIC))])
    carfile.write(out, data, protect)
    return {"path": str(out), "bytes": len(data), "vehicle": prep.vehicle, "problem": POLICY, "kind": kind,
            "segments": n_seg, "nodes": len(pol.trie.seg), "fallback_segments": len(pol.fb_segments),
            "quantum_kwh": pol.quantum_kwh, "policy": pol.params, "payload_bytes": header["payload_bytes"],
            "network_fingerprint": header["network_fingerprint"], "payload_sha256": header["payload_sha256"],
            "ev_min_speed_ms": float(ev_min_speed_ms), "version": version, "key_id": header["key_id"], "signed": header["key_id"] is not None,
            "expires_at": header["expires_at"], "payload_uncompressed_bytes": len(body), "budget_kwh": budget_kwh,
            "geometry_bytes": sizes.get("geometry", 0), "geometry_segments": len(geometry[0]) if geometry else 0,
            "block_bytes": sizes}


def check_budget(budget_kwh) -> float:
    if isinstance(budget_kwh, bool) or not isinstance(budget_kwh, (int, float)) or not math.isfinite(budget_kwh) \
            or budget_kwh < 0:
        raise KerbError(f"--budget-kwh must be a non-negative number of kWh, got {budget_kwh!r}")
    return float(budget_kwh)
