"""The compact ``trie_policy`` payload (layout 3): one segment table shared by the trie, the
fallback and the geometry section; round trip on the real Helsinki network; damaged blocks
refused with one line (never a traceback)."""

from __future__ import annotations

import json
import random
import struct

import numpy as np
import pytest

from pipeline.carfile import ScheduleFileError


def test_segment_table_round_trip():
    from pipeline.packing import PackError, decode_ids, encode_ids, table_order

    rng = random.Random(3)
    osm = {f"{rng.randrange(10**9)}:{rng.randrange(10**10)}-{rng.randrange(10**10)}:{rng.randrange(4)}"
           for _ in range(500)}
    other = {"4215606:18896440-18896440~90099d79:0", "s1", "g1_2-1_3", "ünï:code", "01:2-3:0"}
    ids = table_order(osm | other)
    assert ids[-len(other):] == sorted(other)  # non-canonical ids (leading zero, ~key) stay strings
    data = encode_ids(ids)
    assert decode_ids(data) == ids
    assert len(data) < len("\n".join(ids).encode()) * 0.6
    assert decode_ids(encode_ids([])) == []
    for bad in (data[:-3], data + b"\x00", b"\xff" * 12, encode_ids(["a"])[:-1] + b"\n"):
        with pytest.raises(PackError):
            decode_ids(bad)
    with pytest.raises(ValueError, match="table_order"):
        encode_ids(["s1", "1:2-3:0"])


def test_threshold_profiles_round_trip():
    from pipeline.packing import PackError, decode_profiles, encode_profiles

    rng = np.random.default_rng(5)
    rows = rng.integers(0, 65536, (300, 24))
    rows[::3] = rows[1]           # repeated hourly profiles are stored once
    rows[7] = 65535               # never electric all day
    rows[8] = 0
    data = encode_profiles(rows, 24)
    assert decode_profiles(data, 300, 24).tolist() == rows.ravel().tolist()
    assert len(decode_profiles(encode_profiles(np.zeros((0, 24), int), 24), 0, 24)) == 0
    for bad, n in ((data[:-5], 300), (data, 301), (data, 299), (b"\xfd7zXZ" + data[6:], 300)):
        with pytest.raises(PackError):
            decode_profiles(bad, n, 24)


@pytest.fixture(scope="module")
def shipped(helsinki_network, tmp_path_factory):
    """A policy over random walks on the real Helsinki network, exported with its geometry."""
    from pipeline import carfile
    from pipeline.car.geometry import collect
    from pipeline.db import connect
    from pipeline.plan.vehicle_file import policy_payload, policy_segments
    from pipeline.plan.policy import Policy, Trie

    con = connect(helsinki_network, read_only=True)
    try:
        succ: dict[str, list[str]] = {}
        for a, b in con.execute("SELECT segment_id, next_segment_id FROM segment_successors ORDER BY 1, 2").fetchall():
            succ.setdefault(a, []).append(b)
        rng = random.Random(7)
        starts, routes = sorted(succ), []
        for r in range(30):
            cur = rng.choice(starts)
            path = [cur]
            while len(path) < 25 and succ.get(cur):
                cur = rng.choice(succ[cur])
                path.append(cur)
            routes.append((f"R{r}", path, rng.randint(1, 9)))
        trie = Trie.of(routes)
        seg_cost = {s: np.float32(rng.uniform(0.001, 0.05)) for s in set(trie.seg)}
        fb = sorted(rng.sample(starts, 40))
        nrng = np.random.default_rng(1)
        a = nrng.integers(0, 4000, (len(trie.seg), 24))
        a[::4] = a[0]
        a[5] = 65535
        pol = Policy(trie=trie, cost=np.array([seg_cost[s] for s in trie.seg], np.float32), a_code=a.astype(np.uint16),
                     fb_segments=fb, fb_cost=nrng.uniform(0.001, 0.05, len(fb)).astype(np.float32),
                     fb_code=nrng.integers(0, 65536, (len(fb), 24)).astype(np.uint16), quantum_kwh=0.0005,
                     a_exact=a, fb_exact=a[: len(fb)])
        geometry = collect(con, policy_segments(pol))
    finally:
        con.close()
    body, kind, n_seg, sizes = policy_payload(pol, geometry)
    fields = {"vehicle_id": "v1", "network_fingerprint": "f" * 64, "problem": "policy", "energy": "max",
              "n_origins": n_seg, "kind": kind, "version": 1}
    path = tmp_path_factory.mktemp("layout") / "v1.kerb"
    carfile.write(path, carfile.build(fields, body, None))
    return pol, geometry, path, body, fields, sizes


def test_round_trip_shared_table(shipped):
    from pipeline.car.geometry import GeometryError, decode, encode_lines
    from pipeline.vehicle import VehicleSchedule

    pol, geometry, path, _, _, sizes = shipped
    car = VehicleSchedule.load(path)
    t = car._t
    assert t["name"] == pol.trie.seg and t["parent"] == pol.trie.parent
    assert list(t["cost"]) == pol.cost.tolist() and list(t["a"]) == pol.a_code.ravel().tolist()
    assert list(t["fb_a"]) == pol.fb_code.ravel().tolist() and list(t["fb_cost"]) == pol.fb_cost.tolist()
    assert {s: t["fb"][s] for s in pol.fb_segments} == {s: j for j, s in enumerate(pol.fb_segments)}
    # one table for everything: the trie, the fallback and the geometry (with the successors)
    assert set(car.segments) == set(pol.trie.seg) | set(pol.fb_segments) | set(geometry[0])
    geo = decode(car.sections["geometry"], car.segments)
    alone = decode(encode_lines(*geometry))  # the same section with the names inline
    assert geo.ids == alone.ids and geo.lines == alone.lines and geo.succ == alone.succ
    assert sizes["geometry"] < len(encode_lines(*geometry))  # indices cost less than names
    with pytest.raises(GeometryError, match="segment table"):
        decode(car.sections["geometry"])
    with pytest.raises(GeometryError, match="outside the table"):
        decode(car.sections["geometry"], car.segments[:5])
    # the car's x equals the plan's numbers, node by node (the per-segment cost block included)
    for k in range(0, len(pol.trie.seg), 7):
        code = int(pol.a_code[k, k % 24])
        d = car._answer(k, pol.trie.seg[k], 0.3, k % 24)
        want = 0.0 if code == 65535 else min(max((0.3 - code * pol.quantum_kwh) / float(pol.cost[k]), 0.0), 1.0)
        assert d.x == want and d.source == "route"


def _relabel(body: bytes, edit=None, blocks=None) -> bytes:
    """The payload with its index edited (``edit(index)``) and/or blocks replaced by name."""
    n = struct.unpack("<I", body[:4])[0]
    index = json.loads(body[4:4 + n])
    off, parts = 4 + n, {}
    for name, size in index["blocks"]:
        parts[name], off = body[off:off + size], off + size
    rest = body[off:]
    for name, blob in (blocks or {}).items():
        parts[name] = blob
    index["blocks"] = [[k, len(v)] for k, v in parts.items()]
    if edit:
        edit(index)
    ij = json.dumps(index).encode()
    return struct.pack("<I", len(ij)) + ij + b"".join(parts.values()) + rest


#: What each damaged payload's error line says.
WHY = {"layout 2": "layout 2 not supported", "blocks reordered": "blocks must be",
       "block beyond the payload": "shorter than its index says (block node_cost)",
       "segment count": "the index says", "node count": "1 unexpected trailing bytes",
       "cost mode": "node_cost mode 'hour' unknown", "table truncated": "segment table: count 1000000",
       "thresholds damaged": "threshold block does not decompress", "segment outside the table": "outside its table",
       "costs short": "6 bytes for"}


def test_damaged_blocks_refused_with_one_line(shipped, tmp_path, kerb):
    from pipeline import carfile
    from pipeline.keys import init_keys, load_private_key
    from pipeline.packing import put_uint
    from pipeline.vehicle import VehicleSchedule

    _, _, _, body, fields, _ = shipped
    big = bytearray()
    put_uint(big, 10**6)
    cases = {
        "layout 2": _relabel(body, lambda i: i.update(layout=2)),
        "blocks reordered": _relabel(body, lambda i: i["blocks"].reverse()),
        "block beyond the payload": _relabel(body, lambda i: i["blocks"][3].__setitem__(1, 10**7)),
        "segment count": _relabel(body, lambda i: i.update(segments=i["segments"] + 1)),
        "node count": _relabel(body, lambda i: i.update(nodes=i["nodes"] - 1)),
        "cost mode": _relabel(body, lambda i: i.update(node_cost="hour")),
        "table truncated": _relabel(body, blocks={"segments": bytes(big)}),
        "thresholds damaged": _relabel(body, blocks={"node_a": b"\xfd7zXZ\x00" + b"\x01" * 40}),
        "segment outside the table": _relabel(body, blocks={"fb_seg": bytes(big) * 40}),
        "costs short": _relabel(body, blocks={"node_cost": b"\x00" * 6}),
    }
    for what, payload in cases.items():
        path = tmp_path / f"{what.replace(' ', '_')}.kerb"
        carfile.write(path, carfile.build(fields, payload, None))
        with pytest.raises(ScheduleFileError) as e:
            VehicleSchedule.load(path)
        msg = str(e.value)
        assert msg.startswith(str(path)) and "\n" not in msg and WHY[what] in msg, (what, msg)
    # the car's CLI on a signed file with damaged thresholds: one error line, non-zero exit
    keys = init_keys(tmp_path / "keys")
    path = tmp_path / "signed.kerb"
    carfile.write(path, carfile.build(fields, cases["thresholds damaged"], load_private_key(keys["private_key"])))
    cp = kerb("vehicle", "lookup", str(path), "--public-key", str(keys["public_key"]), "--segment", "x",
              "--remaining-kwh", "0.1")
    assert cp.returncode != 0 and "Traceback" not in cp.stderr
    assert len(cp.stderr.strip().splitlines()) == 1 and "threshold block" in cp.stderr

