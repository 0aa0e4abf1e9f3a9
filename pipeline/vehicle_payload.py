"""The vehicle schedule file's payload read into the lookup tables :mod:`pipeline.vehicle` decides from.

Standard library only (the car imports it): the container around the payload (magic, signed
header, capped zlib, version/expiry/vehicle/network checks) is :mod:`pipeline.carfile`'s, the
``trie_policy`` blocks are read by :mod:`pipeline.payload`; this module checks the payload's
index against the header, reads the arrays and named sections, and builds the tables
(:func:`read_payload`). The writer is :mod:`pipeline.plan.vehicle_file`.

Decompressed payload: a 4-byte little-endian length, that many bytes of JSON index, then packed
little-endian arrays. The header's and the index's ``kind`` says which payload follows:

``closed_form`` (Problems 1-3 as planned by ``kerb plan``, blind to the prefix)
    index ``{"origins": [...], "hours": 24, "kind": "closed_form"}``; float64 ``a[O*H]``,
    ``c[O*H]`` (row-major: origin, then hour); ``x = 1 if c <= 0 else clamp((E - a)/c, 0, 1)``.

``trie_policy`` (the adaptive budget-safe policy, :mod:`pipeline.plan.policy`; the default)
    index ``{"kind": "trie_policy", "layout": 3, "hours": H, "segments": S, "nodes": N,
    "fallback": M, "quantum_kwh": q, "ev_min_speed_ms": v, "blocks": [[name, bytes], ...]}``; then the blocks
    :mod:`pipeline.payload` reads: one segment-id table (S ids, which every block and the
    ``geometry`` section refer to by index, :attr:`pipeline.vehicle.VehicleSchedule.segments`), the trie nodes
    (segment index, n - parent, c_n float32, route count), their thresholds a_n (N x H codes
    in units of q, 65535 = never electric, stored as hourly profiles) and the Markov fallback
    (segment index, cost, M x H codes); ``ev_min_speed_ms`` is the speed under which the car
    drives an electric stretch petrol (an older file without the field: 0, none).

Either kind may be followed by named sections (index ``"sections": [[name, bytes], ...]``,
in that order after the arrays): ``geometry`` is the car runtime's map (:mod:`pipeline.car.geometry`).
"""

from __future__ import annotations

import json
import math
import sys
from array import array
from typing import NamedTuple

from pipeline.carfile import ScheduleFileError
from pipeline.payload import read_policy

#: Payload kinds this reader reads.
KINDS = ("closed_form", "trie_policy")
#: array type codes of the payload's fixed-size integers (``I`` is 4 bytes on every usual ABI)
_CODES = {"I": "I" if array("I").itemsize == 4 else "L", "H": "H", "f": "f", "d": "d"}
#: What a malformed index or array may raise before a check names it: one error line instead.
_MALFORMED = (ValueError, KeyError, TypeError, IndexError, AttributeError, RecursionError, OverflowError)


class Payload(NamedTuple):
    """A payload read by :func:`read_payload`.

    Attributes
    ----------
    kind : str
        One of :data:`KINDS`, as the header and the index say.
    table : dict
        ``closed_form``: origin -> H pairs (a, c); ``trie_policy``: :func:`policy_tables`.
    sections : dict of str to bytes
        The named sections after the arrays (``geometry``), in the index's order.
    """

    kind: str
    table: dict
    sections: dict[str, bytes]


def read_array(code: str, buf: memoryview, n: int, off: int) -> tuple[array, int]:
    """``n`` little-endian items of type ``code`` (``"I"`` uint32, ``"H"``, ``"f"`` or ``"d"``) at
    ``off`` of ``buf``, and the offset after them; :class:`ScheduleFileError` when ``buf`` is shorter."""
    a = array(_CODES[code])
    size = a.itemsize * n
    if off + size > len(buf):
        raise ScheduleFileError("payload shorter than its index says")
    a.frombytes(buf[off:off + size])
    if sys.byteorder == "big":
        a.byteswap()
    return a, off + size


def valid_min_speed(v) -> bool:
    """Whether ``v`` may be a file's ``ev_min_speed_ms`` (a number of m/s in [0, 100))."""
    return not isinstance(v, bool) and isinstance(v, (int, float)) and 0.0 <= v < 100.0


def min_speed(v, path) -> float:
    """The index's ``ev_min_speed_ms`` ``v`` as a float; :class:`ScheduleFileError` naming
    ``path`` when it is not :func:`valid_min_speed`."""
    if not valid_min_speed(v):
        raise ScheduleFileError(f"{path}: malformed payload index (ev_min_speed_ms {v!r})")
    return float(v)


def check_index(index, header: dict, path) -> tuple[list, int, str]:
    """The ``closed_form`` payload index's origins, hours and kind, checked against the header."""
    if not isinstance(index, dict):
        raise ScheduleFileError(f"{path}: malformed payload index (not an object)")
    origins, H, kind = index.get("origins"), index.get("hours"), index.get("kind")
    if not isinstance(origins, list) or not all(isinstance(o, str) for o in origins):
        raise ScheduleFileError(f"{path}: malformed payload index (origins must be a list of strings)")
    if len(set(origins)) != len(origins):
        raise ScheduleFileError(f"{path}: malformed payload index (an origin appears twice)")
    if len(origins) != header["n_origins"]:
        raise ScheduleFileError(f"{path}: payload has {len(origins)} origins, header says n_origins = "
                                f"{header['n_origins']}")
    if isinstance(H, bool) or H != header["hours"]:
        raise ScheduleFileError(f"{path}: payload hours {H!r} differ from the header's {header['hours']}")
    if kind != header["kind"]:
        raise ScheduleFileError(f"{path}: payload kind {kind!r} differs from the header's {header['kind']!r}")
    return origins, H, kind


def read_sections(index: dict, body: memoryview, off: int, path) -> tuple[dict[str, bytes], int]:
    """The payload's extra sections after the policy arrays (#18: ``geometry``), as the index
    lists them, and the offset after them."""
    out: dict[str, bytes] = {}
    for name, size in index.get("sections", []):
        if not isinstance(name, str) or isinstance(size, bool) or not isinstance(size, int) or size < 0:
            raise ScheduleFileError(f"{path}: malformed payload index (sections)")
        if off + size > len(body):
            raise ScheduleFileError(f"{path}: payload shorter than its index says (section {name[:40]})")
        out[name], off = bytes(body[off:off + size]), off + size
    return out, off


def policy_tables(index: dict, body: memoryview, off: int, H: int, path) -> tuple[dict, int]:
    """The ``trie_policy`` blocks at ``off`` (:func:`pipeline.payload.read_policy`) as the tables
    :class:`pipeline.vehicle.VehicleSchedule` looks up, and the offset after the blocks.

    The tables: ``child`` ((parent node, segment) -> node), ``parent``, ``name`` (node -> segment),
    ``at`` (segment -> its nodes, the most driven first: the anchor's candidates), ``cost`` and
    ``a`` (c_n, threshold codes N x H), ``fb`` (segment -> fallback row), ``fb_cost``, ``fb_a``,
    ``q`` (kWh per code), ``H``, ``segments`` (the shared table) and ``ev_min_speed_ms``.
    """
    blk, off = read_policy(index, body, off, H, path)
    segs, seg, up, count = blk["segments"], blk["node_seg"], blk["node_up"], blk["node_count"]
    N, M = len(seg), len(blk["fb_seg"])
    child: dict[tuple[int, str], int] = {}
    parent = [k - up[k] for k in range(N)]
    names = [segs[i] for i in seg]
    at: dict[str, list[int]] = {}
    for k in range(N):
        if parent[k] < -1:
            raise ScheduleFileError(f"{path}: trie node {k} has a parent before the first node")
        child[(parent[k], names[k])] = k
        at.setdefault(names[k], []).append(k)
    for nodes in at.values():  # anchoring prefers the most driven node
        nodes.sort(key=lambda k: (-count[k], k))
    fallback = {segs[blk["fb_seg"][j]]: j for j in range(M)}
    return {"child": child, "parent": parent, "name": names, "at": at, "cost": blk["node_cost"],
            "a": blk["node_a"], "fb": fallback, "fb_cost": blk["fb_cost"], "fb_a": blk["fb_a"],
            "q": float(index["quantum_kwh"]), "H": H, "segments": segs,
            "ev_min_speed_ms": min_speed(index.get("ev_min_speed_ms", 0.0), path)}, off


def read_payload(header: dict, body: memoryview, path) -> Payload:
    """The decompressed payload ``body`` of the file at ``path``, checked against its verified
    ``header`` (:func:`pipeline.carfile.read`).

    Parameters
    ----------
    header : dict
        The container's header (its ``kind``, ``hours``, ``n_origins``).
    body : memoryview
        The payload: index length, JSON index, arrays or blocks, sections.
    path
        The file, named in every error.

    Returns
    -------
    Payload

    Raises
    ------
    ScheduleFileError
        One line saying what is wrong (any malformed index or array, whatever it trips on).
    """
    try:
        return _read(header, body, path)
    except ScheduleFileError:
        raise
    except _MALFORMED as e:
        raise ScheduleFileError(f"{path}: malformed payload index ({type(e).__name__}: {str(e)[:80]})") from None


def _read(header: dict, body: memoryview, path) -> Payload:
    n = int.from_bytes(body[:4], "little")
    if len(body) < 4 or 4 + n > len(body):
        raise ScheduleFileError(f"{path}: malformed payload index (length {n} beyond the payload)")
    index = json.loads(bytes(body[4:4 + n]))
    if not isinstance(index, dict):
        raise ScheduleFileError(f"{path}: malformed payload index (not an object)")
    kind = index.get("kind")
    if kind not in KINDS or kind != header.get("kind"):
        raise ScheduleFileError(f"{path}: unknown payload kind {kind!r} (header says {header.get('kind')!r})")
    off = 4 + n
    if kind == "closed_form":
        origins, H, kind = check_index(index, header, path)
        m = len(origins) * H
        a, off = read_array("d", body, m, off)
        c, off = read_array("d", body, m, off)
        if not all(map(math.isfinite, a)) or not all(map(math.isfinite, c)):
            raise ScheduleFileError(f"{path}: payload holds NaN or infinite energies")
        table = {s: tuple((a[o * H + h], c[o * H + h]) for h in range(H)) for o, s in enumerate(origins)}
    else:
        H = index.get("hours")
        if isinstance(H, bool) or H != header["hours"]:
            raise ScheduleFileError(f"{path}: payload hours {H!r} differ from the header's {header['hours']}")
        table, off = policy_tables(index, body, off, H, path)
    sections, off = read_sections(index, body, off, path)
    if off != len(body):
        raise ScheduleFileError(f"{path}: payload longer than its index says")
    return Payload(kind, table, sections)
