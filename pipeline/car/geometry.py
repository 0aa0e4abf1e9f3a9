"""The export's geometry section: where the plan's segments lie, compact enough for the car.

The car locates itself on the segments its plan covers plus their successors (so it can tell
that it left the plan) and on nothing else. :func:`encode` (server side, in ``kerb export``)
writes them; :func:`decode` (car side, standard library only) reads them back.

Section layout (``zlib`` of)::

    b"KGEO" version(1 byte, 2)
    varint n, then n JSON bytes    {"lat0", "lon0", "q": quantum_m, "n": segments, "ids": "inline"|"table"}
    "inline": varint n, then n UTF-8 bytes   segment ids joined by "\\n" (encoded order)
    "table":  per segment a zigzag-varint delta of its index in the export's segment table
              (:mod:`pipeline.packing`, shared with the policy: the ids are stored once)
    per segment                    varint vertex count, then zigzag-varint deltas of the
                                   quantised (x, y) of every vertex (from the previous vertex
                                   written, across segments: neighbours share end points)
    per segment                    varint successor count, then zigzag-varint deltas of the
                                   successor indices (sorted, from the segment's own index)

Coordinates are metres in a local equirectangular frame about (``lat0``, ``lon0``), the
centre of the covered area: over a city (< 20 km) its scale error is below 0.2 %, and the
car projects its fixes with the same formula (:meth:`Geometry.to_local`), so distances between
a fix and a nearby segment are exact to well under a metre. The quantum (0.5 m by default)
bounds the vertex error at 0.36 m, far below a GPS fix's error.
"""

from __future__ import annotations

import json
import math
import zlib
from dataclasses import dataclass

from pipeline.packing import PackError, Reader, put_int, put_uint

MAGIC = b"KGEO"
#: 2: ids either inline or indices into the export's shared segment table (``"ids"`` in meta).
VERSION = 2
#: Earth radius of the local frame (m; the WGS84 mean radius).
EARTH_R = 6_371_008.8
#: Decompressed size cap (bytes): a section never inflates past it (a crafted one cannot
#: exhaust the car's memory).
MAX_INFLATED = 16 << 20


class GeometryError(ValueError):
    """The geometry section is missing, truncated or malformed."""


# -- the decoded geometry ----------------------------------------------------------------

@dataclass
class Geometry:
    """Segment polylines in a local metric frame.

    Attributes
    ----------
    ids : list of str
        Segment ids, index = position.
    lines : list of list of (float, float)
        Vertices of each segment in metres (x east, y north).
    succ : list of tuple of int
        Successor indices of each segment (only those inside the section).
    lat0, lon0 : float
        Origin of the local frame (degrees).
    quantum_m : float
    """

    ids: list[str]
    lines: list[list[tuple[float, float]]]
    succ: list[tuple[int, ...]]
    lat0: float
    lon0: float
    quantum_m: float

    def __post_init__(self):
        self._kx = EARTH_R * math.cos(math.radians(self.lat0)) * math.pi / 180.0
        self._ky = EARTH_R * math.pi / 180.0
        self.index = {s: i for i, s in enumerate(self.ids)}
        self.length = [sum(math.hypot(b[0] - a[0], b[1] - a[1]) for a, b in zip(ln, ln[1:])) for ln in self.lines]

    def to_local(self, lat: float, lon: float) -> tuple[float, float]:
        """(x, y) metres of a WGS84 point in the section's frame."""
        return (lon - self.lon0) * self._kx, (lat - self.lat0) * self._ky

    def to_wgs84(self, x: float, y: float) -> tuple[float, float]:
        """(lat, lon) of a local point (inverse of :meth:`to_local`)."""
        return self.lat0 + y / self._ky, self.lon0 + x / self._kx

    def __len__(self) -> int:
        return len(self.ids)


def local_frame(lat0: float, lon0: float):
    """The projection :meth:`Geometry.to_local` uses, as a function ``(lat, lon) -> (x, y)``."""
    kx = EARTH_R * math.cos(math.radians(lat0)) * math.pi / 180.0
    ky = EARTH_R * math.pi / 180.0
    return lambda lat, lon: ((lon - lon0) * kx, (lat - lat0) * ky)


# -- encode / decode ---------------------------------------------------------------------

def encode_lines(ids: list[str], lines_wgs84: list[list[tuple[float, float]]], succ: dict[str, list[str]],
                 quantum_m: float = 0.5, table: dict[str, int] | None = None) -> bytes:
    """Encode polylines given as ``[(lon, lat), ...]`` per segment (pure Python).

    Parameters
    ----------
    ids : list of str
    lines_wgs84 : list of list of (lon, lat)
    succ : dict
        segment_id -> successor ids (those not in ``ids`` are dropped).
    quantum_m : float
        Coordinate resolution (m).
    table : dict, optional
        segment_id -> index in the export's shared segment table: the section then stores
        indices, not names (:func:`decode` needs the table back). Default: names inline.

    Returns
    -------
    bytes
        The zlib-compressed section.
    """
    if len(ids) != len(lines_wgs84):
        raise ValueError("ids and lines differ in length")
    pts = [p for ln in lines_wgs84 for p in ln]
    if pts:
        lon0 = (min(p[0] for p in pts) + max(p[0] for p in pts)) / 2.0
        lat0 = (min(p[1] for p in pts) + max(p[1] for p in pts)) / 2.0
    else:
        lon0 = lat0 = 0.0
    lat0, lon0 = round(lat0, 7), round(lon0, 7)
    proj = local_frame(lat0, lon0)
    pos = {s: i for i, s in enumerate(ids)}
    out = bytearray(MAGIC)
    out.append(VERSION)
    meta = json.dumps({"lat0": lat0, "lon0": lon0, "q": quantum_m, "n": len(ids),
                       "ids": "inline" if table is None else "table"}, separators=(",", ":")).encode()
    put_uint(out, len(meta))
    out += meta
    if table is None:
        names = "\n".join(ids).encode()
        put_uint(out, len(names))
        out += names
    else:
        prev = 0
        for s in ids:
            put_int(out, table[s] - prev)
            prev = table[s]
    px = py = 0
    for ln in lines_wgs84:
        put_uint(out, len(ln))
        for lon, lat in ln:
            x, y = proj(lat, lon)
            qx, qy = round(x / quantum_m), round(y / quantum_m)
            put_int(out, qx - px)
            put_int(out, qy - py)
            px, py = qx, qy
    for i, s in enumerate(ids):
        nxt = sorted({pos[t] for t in succ.get(s, ()) if t in pos})
        put_uint(out, len(nxt))
        prev = i
        for j in nxt:
            put_int(out, j - prev)
            prev = j
    return zlib.compress(bytes(out), 9)


def decode(data: bytes, table: list[str] | None = None) -> Geometry:
    """Read a geometry section (standard library only).

    Parameters
    ----------
    data : bytes
    table : list of str, optional
        The export's segment table (:attr:`pipeline.vehicle.VehicleSchedule.segments`), needed
        by a section that stores indices into it.

    Raises
    ------
    GeometryError
        Not a section, an unknown version, truncated or inconsistent.
    """
    try:
        return _decode(data, table)
    except PackError as e:
        raise GeometryError(str(e)) from None


def _decode(data: bytes, table: list[str] | None) -> Geometry:
    try:
        d = zlib.decompressobj()
        raw = d.decompress(data, MAX_INFLATED)
        if d.unconsumed_tail:
            raise GeometryError(f"geometry section inflates past {MAX_INFLATED} bytes")
    except zlib.error as e:
        raise GeometryError(f"geometry section does not decompress ({e})") from None
    if raw[:4] != MAGIC:
        raise GeometryError("not a geometry section (bad magic)")
    if len(raw) < 5 or raw[4] != VERSION:
        raise GeometryError(f"geometry section version {raw[4] if len(raw) > 4 else None!r} not supported")
    r = Reader(raw, 5, what="geometry section")
    try:
        meta = json.loads(r.bytes(r.uint()))
        lat0, lon0, q, n = float(meta["lat0"]), float(meta["lon0"]), float(meta["q"]), int(meta["n"])
        mode = meta["ids"]
    except (ValueError, KeyError, TypeError) as e:
        raise GeometryError(f"geometry section: bad meta ({e})") from None
    if not (math.isfinite(lat0) and math.isfinite(lon0) and q > 0 and -90 < lat0 < 90) or not 0 <= n <= len(raw):
        raise GeometryError("geometry section: meta out of range")
    if mode == "inline":
        try:
            names = r.bytes(r.uint()).decode("utf-8", errors="strict")
        except UnicodeDecodeError:
            raise GeometryError("geometry section: ids are not UTF-8") from None
        ids = names.split("\n") if n else []
    elif mode == "table":
        if table is None:
            raise GeometryError("geometry section refers to the export's segment table, none given")
        ids, k = [], 0
        for _ in range(n):
            k += r.int()
            if not 0 <= k < len(table):
                raise GeometryError(f"geometry section: segment index {k} outside the table of {len(table)}")
            ids.append(table[k])
    else:
        raise GeometryError(f"geometry section: unknown id mode {str(mode)[:20]!r}")
    if len(ids) != n or len(set(ids)) != n:
        raise GeometryError(f"geometry section: {len(set(ids))} distinct ids for {n} segments")
    lines: list[list[tuple[float, float]]] = []
    px = py = 0
    for _ in range(n):
        k = r.uint()
        if k < 2 or k > len(raw):
            raise GeometryError(f"geometry section: a segment with {k} vertices")
        ln = []
        for _ in range(k):
            px += r.int()
            py += r.int()
            ln.append((px * q, py * q))
        lines.append(ln)
    succ: list[tuple[int, ...]] = []
    for i in range(n):
        k = r.count(n)
        prev, nxt = i, []
        for _ in range(k):
            prev += r.int()
            if not 0 <= prev < n:
                raise GeometryError(f"geometry section: successor index {prev} out of range")
            nxt.append(prev)
        succ.append(tuple(nxt))
    r.done()
    return Geometry(ids, lines, succ, lat0, lon0, q)


def collect(con, segment_ids, with_successors: bool = True):
    """``(ids, lines, successors)`` of ``segment_ids`` (and their successors) from a kerb
    database, ids in chain order (small deltas), lines as ``[(lon, lat), ...]``; None when
    none of them has a geometry (a synthetic network: nothing to locate the car on)."""
    import shapely  # server side only: the car needs nothing but decode()

    want = sorted(set(segment_ids))
    # One list parameter (unnest) instead of a temp table: DuckDB inserts row by row are slow.
    succ_sql = ("SELECT segment_id, next_segment_id FROM segment_successors "
                "WHERE segment_id IN (SELECT unnest(?::VARCHAR[]))")
    ids = set(want)
    if with_successors:
        ids.update(t for _, t in con.execute(succ_sql, [want]).fetchall())
    ids = sorted(ids)
    rows = con.execute("SELECT segment_id, geometry FROM segments WHERE segment_id IN (SELECT unnest(?::VARCHAR[])) "
                       "ORDER BY segment_id", [ids]).fetchall()
    all_succ = con.execute(succ_sql, [ids]).fetchall()
    rows = [r for r in rows if r[1] is not None]  # a table without geometry (a synthetic network)
    if not rows:
        return None
    order = [r[0] for r in rows]
    geoms = shapely.from_wkb([bytes(r[1]) for r in rows])
    lines = [[(float(x), float(y)) for x, y in shapely.get_coordinates(g)] for g in geoms]
    succ: dict[str, list[str]] = {}
    for a, b in all_succ:
        succ.setdefault(a, []).append(b)
    return _chain_order(order, succ), _reorder(order, lines, succ), succ


def encode(con, segment_ids, quantum_m: float = 0.5, with_successors: bool = True,
           table: dict[str, int] | None = None) -> bytes:
    """The section for ``segment_ids`` (and their successors) from a kerb database.

    Parameters
    ----------
    con : duckdb.DuckDBPyConnection
        With ``segments`` (WKB WGS84 ``geometry``) and ``segment_successors``.
    segment_ids : iterable of str
        The segments the plan covers.
    quantum_m : float
    with_successors : bool
        Add every successor of a covered segment (the car sees itself leave the plan).
    table : dict, optional
        See :func:`encode_lines` (must hold every segment :func:`collect` returns).

    Returns
    -------
    bytes
        Empty when none of the segments has a geometry (nothing for the car to locate itself on).
    """
    got = collect(con, segment_ids, with_successors)
    if got is None:
        return b""
    ids, lines, succ = got
    return encode_lines(ids, lines, succ, quantum_m, table)


def _chain_order(ids: list[str], succ: dict[str, list[str]]) -> list[str]:
    """Ids in an order where a segment tends to follow its predecessor (smaller deltas)."""
    left = dict.fromkeys(ids)
    out: list[str] = []
    for s in ids:
        while s in left:
            del left[s]
            out.append(s)
            s = next((t for t in succ.get(s, ()) if t in left), None)
    return out


def _reorder(ids: list[str], lines: list, succ: dict[str, list[str]]) -> list:
    by = dict(zip(ids, lines))
    return [by[s] for s in _chain_order(ids, succ)]
