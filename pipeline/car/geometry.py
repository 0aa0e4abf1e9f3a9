"""The export's geometry section: where the plan's segments lie, compact enough for the car.

The car locates itself on the segments its plan covers plus their successors (so it can tell
that it left the plan) and on nothing else. :func:`encode` (server side, in ``kerb export``)
writes them; :func:`decode` (car side, standard library only) reads them back.

Section layout (``zlib`` of)::

    b"KGEO" version(1 byte)
    varint n, then n JSON bytes    {"lat0", "lon0", "q": quantum_m, "n": segments}
    varint n, then n UTF-8 bytes   segment ids joined by "\\n" (encoded order)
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

MAGIC = b"KGEO"
VERSION = 1
#: Earth radius of the local frame (m; the WGS84 mean radius).
EARTH_R = 6_371_008.8
#: Decompressed size cap (bytes): a section never inflates past it (a crafted one cannot
#: exhaust the car's memory).
MAX_INFLATED = 16 << 20


class GeometryError(ValueError):
    """The geometry section is missing, truncated or malformed."""


# -- varints -----------------------------------------------------------------------------

def _put(out: bytearray, v: int) -> None:
    while v >= 0x80:
        out.append((v & 0x7F) | 0x80)
        v >>= 7
    out.append(v)


def _zz(v: int) -> int:
    return (v << 1) if v >= 0 else ((-v << 1) - 1)


def _unzz(v: int) -> int:
    return (v >> 1) if not v & 1 else -((v + 1) >> 1)


class _Reader:
    def __init__(self, buf: bytes):
        self.buf, self.pos = buf, 0

    def uint(self) -> int:
        v = shift = 0
        buf, pos = self.buf, self.pos
        while True:
            if pos >= len(buf):
                raise GeometryError("geometry section truncated")
            b = buf[pos]
            pos += 1
            v |= (b & 0x7F) << shift
            if b < 0x80:
                break
            shift += 7
            if shift > 63:
                raise GeometryError("geometry section: varint too long")
        self.pos = pos
        return v

    def bytes(self, n: int) -> bytes:
        if self.pos + n > len(self.buf):
            raise GeometryError("geometry section truncated")
        b = self.buf[self.pos:self.pos + n]
        self.pos += n
        return b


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
                 quantum_m: float = 0.5) -> bytes:
    """Encode polylines given as ``[(lon, lat), ...]`` per segment (pure Python).

    Parameters
    ----------
    ids : list of str
    lines_wgs84 : list of list of (lon, lat)
    succ : dict
        segment_id -> successor ids (those not in ``ids`` are dropped).
    quantum_m : float
        Coordinate resolution (m).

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
    meta = json.dumps({"lat0": lat0, "lon0": lon0, "q": quantum_m, "n": len(ids)}, separators=(",", ":")).encode()
    _put(out, len(meta))
    out += meta
    names = "\n".join(ids).encode()
    _put(out, len(names))
    out += names
    px = py = 0
    for ln in lines_wgs84:
        _put(out, len(ln))
        for lon, lat in ln:
            x, y = proj(lat, lon)
            qx, qy = round(x / quantum_m), round(y / quantum_m)
            _put(out, _zz(qx - px))
            _put(out, _zz(qy - py))
            px, py = qx, qy
    for i, s in enumerate(ids):
        nxt = sorted({pos[t] for t in succ.get(s, ()) if t in pos})
        _put(out, len(nxt))
        prev = i
        for j in nxt:
            _put(out, _zz(j - prev))
            prev = j
    return zlib.compress(bytes(out), 9)


def decode(data: bytes) -> Geometry:
    """Read a geometry section (standard library only).

    Raises
    ------
    GeometryError
        Not a section, an unknown version, truncated or inconsistent.
    """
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
    r = _Reader(raw)
    r.pos = 5
    try:
        meta = json.loads(r.bytes(r.uint()))
        lat0, lon0, q, n = float(meta["lat0"]), float(meta["lon0"]), float(meta["q"]), int(meta["n"])
    except (ValueError, KeyError, TypeError) as e:
        raise GeometryError(f"geometry section: bad meta ({e})") from None
    if not (math.isfinite(lat0) and math.isfinite(lon0) and q > 0 and -90 < lat0 < 90) or n < 0:
        raise GeometryError("geometry section: meta out of range")
    names = r.bytes(r.uint()).decode("utf-8", errors="strict")
    ids = names.split("\n") if n else []
    if len(ids) != n:
        raise GeometryError(f"geometry section: {len(ids)} ids for {n} segments")
    lines: list[list[tuple[float, float]]] = []
    px = py = 0
    for _ in range(n):
        k = r.uint()
        if k < 2 or k > len(raw):
            raise GeometryError(f"geometry section: a segment with {k} vertices")
        ln = []
        for _ in range(k):
            px += _unzz(r.uint())
            py += _unzz(r.uint())
            ln.append((px * q, py * q))
        lines.append(ln)
    succ: list[tuple[int, ...]] = []
    for i in range(n):
        k = r.uint()
        prev, nxt = i, []
        for _ in range(k):
            prev += _unzz(r.uint())
            if not 0 <= prev < n:
                raise GeometryError(f"geometry section: successor index {prev} out of range")
            nxt.append(prev)
        succ.append(tuple(nxt))
    if r.pos != len(raw):
        raise GeometryError(f"geometry section: {len(raw) - r.pos} unexpected trailing bytes")
    return Geometry(ids, lines, succ, lat0, lon0, q)


def encode(con, segment_ids, quantum_m: float = 0.5, with_successors: bool = True) -> bytes:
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

    Returns
    -------
    bytes
        Empty when none of the segments has a geometry (nothing for the car to locate itself on).
    """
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
        return b""
    order = [r[0] for r in rows]
    geoms = shapely.from_wkb([bytes(r[1]) for r in rows])
    lines = [[(float(x), float(y)) for x, y in shapely.get_coordinates(g)] for g in geoms]
    succ: dict[str, list[str]] = {}
    for a, b in all_succ:
        succ.setdefault(a, []).append(b)
    return encode_lines(_chain_order(order, succ), _reorder(order, lines, succ), succ, quantum_m)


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
