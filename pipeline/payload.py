"""Reader of the ``trie_policy`` payload's blocks (layout 3; standard library only, the car imports it).

After the payload's JSON index (:mod:`pipeline.vehicle_payload`) come these blocks, in this order, each
as long as the index's ``"blocks": [[name, bytes], ...]`` says (written by
:func:`pipeline.plan.vehicle_file.policy_payload`):

==============  ==========================================================================
``segments``    the one segment-id table (:func:`pipeline.packing.decode_ids`); every other
                block and the ``geometry`` section name segments by their index in it
``node_seg``    N zigzag varints: the node's segment index minus its parent's (0 at a root)
``node_up``     N varints: n - parent (n + 1 for a first segment)
``node_cost``   float32: c_n (kWh), per node, or (index ``"node_cost": "segment"``, c_n being
                a cost of the segment) once per distinct segment in first-node order
``node_count``  N varints: routes driven through the node
``node_a``      N x H threshold codes (units of ``quantum_kwh``, 65535 = never electric),
                as hourly profiles (:func:`pipeline.packing.decode_profiles`)
``fb_seg``      M varints, ``fb_cost`` float32[M], ``fb_a`` M x H codes: the Markov fallback
==============  ==========================================================================

Every count is checked against the bytes that hold it before anything is allocated, and
every failure is one :class:`pipeline.carfile.ScheduleFileError` line naming the block.
"""

from __future__ import annotations

import sys
from array import array

from pipeline.carfile import ScheduleFileError
from pipeline.packing import PackError, Reader, decode_ids, decode_profiles

#: The ``trie_policy`` layout this reader understands.
LAYOUT = 3
BLOCKS = ("segments", "node_seg", "node_up", "node_cost", "node_count", "node_a", "fb_seg", "fb_cost", "fb_a")


def _count(index: dict, key: str, cap: int, path) -> int:
    v = index.get(key)
    if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= cap:
        raise ScheduleFileError(f"{path}: malformed payload index ({key} = {str(v)[:20]}, at most {cap})")
    return v


def _uints(buf, start: int, end: int, n: int, name: str) -> list[int]:
    r = Reader(buf, start, end, f"block {name}")
    out = [r.uint() for _ in range(n)]
    r.done()
    return out


def _floats(buf, start: int, end: int, n: int, name: str) -> array:
    a = array("f")
    if end - start != a.itemsize * n:
        raise PackError(f"block {name}: {end - start} bytes for {n} float32")
    a.frombytes(buf[start:end])
    if sys.byteorder == "big":
        a.byteswap()
    return a


def _seg_indices(body, span: tuple[int, int], up: list[int], S: int) -> list[int]:
    """Node segment indices from their deltas to the parent's (first nodes: from 0)."""
    r = Reader(body, *span, "block node_seg")
    seg: list[int] = []
    for k, u in enumerate(up):
        p = k - u
        if p < -1:
            raise PackError(f"trie node {k} has a parent before the first node")
        s = r.int() + (seg[p] if p >= 0 else 0)
        if not 0 <= s < S:
            raise PackError(f"block node_seg: node {k} names segment {s} outside the table of {S}")
        seg.append(s)
    r.done()
    return seg


def _node_costs(mode, body, span: tuple[int, int], node_seg: list[int]) -> array:
    """c_n of every node: stored per node, or (``segment``) once per segment at its first node."""
    if mode == "node":
        return _floats(body, *span, len(node_seg), "node_cost")
    if mode != "segment":
        raise PackError(f"node_cost mode {str(mode)[:20]!r} unknown")
    first = dict.fromkeys(node_seg)
    vals = _floats(body, *span, len(first), "node_cost")
    for s, c in zip(first, vals):
        first[s] = c
    return array("f", (first[s] for s in node_seg))


def read_policy(index: dict, body, off: int, hours: int, path) -> tuple[dict, int]:
    """The blocks of a ``trie_policy`` payload starting at ``body[off]``.

    Returns
    -------
    dict, int
        ``segments`` (list of str), ``node_seg``, ``node_up``, ``node_cost``, ``node_count``,
        ``node_a`` (N*H codes), ``fb_seg``, ``fb_cost``, ``fb_a``; and the offset after them.

    Raises
    ------
    ScheduleFileError
        Another layout, a block list that is not :data:`BLOCKS`, a block beyond the payload,
        or a block that does not decode to its index's counts.
    """
    if index.get("layout") != LAYOUT:
        raise ScheduleFileError(f"{path}: trie_policy layout {str(index.get('layout'))[:20]} not supported "
                                f"(this loader reads {LAYOUT}; re-export)")
    room = len(body) - off
    S, N, M = (_count(index, k, room, path) for k in ("segments", "nodes", "fallback"))
    blocks = index.get("blocks")
    if not isinstance(blocks, list) or [b[0] if isinstance(b, list) and len(b) == 2 else None
                                        for b in blocks] != list(BLOCKS):
        raise ScheduleFileError(f"{path}: malformed payload index (blocks must be {', '.join(BLOCKS)})")
    spans = {}
    for name, size in blocks:
        if isinstance(size, bool) or not isinstance(size, int) or not 0 <= size <= len(body) - off:
            raise ScheduleFileError(f"{path}: payload shorter than its index says (block {name})")
        spans[name], off = (off, off + size), off + size
    try:
        out = {"segments": decode_ids(body, *spans["segments"])}
        if len(out["segments"]) != S:
            raise PackError(f"segment table holds {len(out['segments'])} ids, the index says {S}")
        for name, n in (("node_up", N), ("node_count", N), ("fb_seg", M)):
            out[name] = _uints(body, *spans[name], n, name)
        out["node_seg"] = _seg_indices(body, spans["node_seg"], out["node_up"], S)
        out["node_cost"] = _node_costs(index.get("node_cost"), body, spans["node_cost"], out["node_seg"])
        out["fb_cost"] = _floats(body, *spans["fb_cost"], M, "fb_cost")
        for name, n in (("node_a", N), ("fb_a", M)):
            start, end = spans[name]
            out[name] = decode_profiles(bytes(body[start:end]), n, hours)
    except PackError as e:
        raise ScheduleFileError(f"{path}: malformed payload ({e})") from None
    if any(i >= S for i in out["node_seg"]) or any(i >= S for i in out["fb_seg"]):
        raise ScheduleFileError(f"{path}: payload names a segment outside its table")
    return out, off
