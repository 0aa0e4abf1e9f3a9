"""Compact, bounded binary blocks of the vehicle export (standard library only; the car imports it).

* varints (LEB128) and zigzag signed varints, read by :class:`Reader` with a bounds check on
  every byte, so a truncated or crafted block is one :class:`PackError`, never an IndexError;
* the **segment-id table** every payload section refers to by index (:func:`encode_ids`,
  :func:`decode_ids`). kerb's ids are ``way:u-v:part`` (OSM way, from node, to node, piece):
  those are stored as a dictionary of their OSM nodes and four integer columns (way, from
  node, to node, piece; see :func:`encode_ids`), runs of varints which the container's zlib
  compresses far better than the strings (5 -> 3.6 B per Dublin id); any other id
  (a parallel edge's ``v~key``, synthetic ids) follows as UTF-8 joined by newlines.
* hourly threshold profiles (:func:`encode_profiles`, :func:`decode_profiles`): rows of 24
  uint16 codes, each either a reference to an earlier equal row or the row itself as
  zigzag deltas over the hours, the whole block ``lzma``-compressed (the codes are the bulk
  of the file and lzma's context model takes ~12 % off zlib's figure), laid out so the car
  decodes it mostly in C (array, slicing, accumulate).
"""

from __future__ import annotations

import lzma
import re
import sys
from array import array
from itertools import accumulate

#: ``way:u-v:part`` with canonical decimal integers (so the columns give back the same string).
_ID = re.compile(r"(0|[1-9][0-9]{0,18}):(0|[1-9][0-9]{0,18})-(0|[1-9][0-9]{0,18}):(0|[1-9][0-9]{0,18})")


class PackError(ValueError):
    """A block is truncated or malformed."""


def put_uint(out: bytearray, v: int) -> None:
    """Append the LEB128 varint of ``v >= 0``."""
    while v >= 0x80:
        out.append((v & 0x7F) | 0x80)
        v >>= 7
    out.append(v)


def zigzag(v: int) -> int:
    return (v << 1) if v >= 0 else ((-v << 1) - 1)


def unzigzag(v: int) -> int:
    return (v >> 1) if not v & 1 else -((v + 1) >> 1)


def put_int(out: bytearray, v: int) -> None:
    """Append the zigzag varint of a signed ``v``."""
    put_uint(out, zigzag(v))


class Reader:
    """Bounded reader over ``buf[pos:end]``; every read past ``end`` raises :class:`PackError`."""

    def __init__(self, buf, pos: int = 0, end: int | None = None, what: str = "block"):
        self.buf, self.pos, self.what = buf, pos, what
        self.end = len(buf) if end is None else end

    def uint(self) -> int:
        v = shift = 0
        buf, pos, end = self.buf, self.pos, self.end
        while True:
            if pos >= end:
                raise PackError(f"{self.what} truncated")
            b = buf[pos]
            pos += 1
            v |= (b & 0x7F) << shift
            if b < 0x80:
                break
            shift += 7
            if shift > 63:
                raise PackError(f"{self.what}: varint too long")
        self.pos = pos
        return v

    def int(self) -> int:
        return unzigzag(self.uint())

    def bytes(self, n: int) -> bytes:
        if n < 0 or self.pos + n > self.end:
            raise PackError(f"{self.what} truncated")
        b = bytes(self.buf[self.pos:self.pos + n])
        self.pos += n
        return b

    def count(self, cap: int) -> int:
        """A length field, refused when above ``cap`` (a crafted count cannot make the reader loop)."""
        n = self.uint()
        if n > cap:
            raise PackError(f"{self.what}: count {n} larger than the block allows ({cap})")
        return n

    def done(self) -> None:
        if self.pos != self.end:
            raise PackError(f"{self.what}: {self.end - self.pos} unexpected trailing bytes")


# -- the segment-id table ----------------------------------------------------------------

def _key(s: str):
    m = _ID.fullmatch(s)
    return tuple(int(g) for g in m.groups()) if m else None


def table_order(ids) -> list[str]:
    """The ids in the order :func:`encode_ids` stores them (index = position in the payload):
    those of the ``way:u-v:part`` form by their integers, then any other (sorted)."""
    keys = {s: _key(s) for s in set(ids)}
    return (sorted((s for s, k in keys.items() if k is not None), key=keys.__getitem__)
            + sorted(s for s, k in keys.items() if k is None))


def encode_ids(ids: list[str]) -> bytes:
    """The table of ``ids`` (already in :func:`table_order`).

    Layout: varint count K of the ``way:u-v:part`` ids; the OSM nodes they name (varint count,
    then ascending varint deltas: ids share their nodes, a segment's ``v`` is its successor's
    ``u``); the byte sizes of the four columns, then the columns (zigzag varints: way delta
    from the previous id, ``u``'s node index delta from the previous ``u``'s, ``v``'s node
    index delta from ``u``'s, and the piece). Then varint count of the other ids, varint byte
    size and their UTF-8 joined by newlines."""
    keys = [_key(s) for s in ids]
    k = next((i for i, key in enumerate(keys) if key is None), len(ids))
    if any(key is not None for key in keys[k:]):
        raise ValueError("ids are not in table_order()")
    nodes = sorted({n for key in keys[:k] for n in key[1:3]})
    at = {n: i for i, n in enumerate(nodes)}
    out = bytearray()
    put_uint(out, k)
    put_uint(out, len(nodes))
    prev = 0
    for n in nodes:
        put_uint(out, n - prev)
        prev = n
    cols = [bytearray() for _ in range(4)]
    pw = pu = 0
    for w, u, v, p in keys[:k]:
        put_int(cols[0], w - pw)
        put_int(cols[1], at[u] - pu)
        put_int(cols[2], at[v] - at[u])
        put_uint(cols[3], p)
        pw, pu = w, at[u]
    for c in cols:
        put_uint(out, len(c))
    for c in cols:
        out += c
    text = "\n".join(ids[k:]).encode()
    put_uint(out, len(ids) - k)
    put_uint(out, len(text))
    return bytes(out + text)


def decode_ids(buf, pos: int = 0, end: int | None = None) -> list[str]:
    """Read a table written by :func:`encode_ids` from ``buf[pos:end]`` (all of it)."""
    r = Reader(buf, pos, end, "segment table")
    n = r.count(r.end - r.pos)  # every id takes at least one byte
    nodes, v = [], 0
    for _ in range(r.count(r.end - r.pos)):
        v += r.uint()
        nodes.append(v)
    sizes = [r.uint() for _ in range(4)]
    cols = []
    for size in sizes:
        if size > r.end - r.pos:
            raise PackError("segment table truncated")
        cols.append(Reader(buf, r.pos, r.pos + size, "segment table"))
        r.pos += size
    ids, w, u = [], 0, 0
    for _ in range(n):
        w += cols[0].int()
        u += cols[1].int()
        v, p = u + cols[2].int(), cols[3].uint()
        if w < 0 or not 0 <= u < len(nodes) or not 0 <= v < len(nodes):
            raise PackError("segment table: an id column out of range")
        ids.append(f"{w}:{nodes[u]}-{nodes[v]}:{p}")
    for c in cols:
        c.done()
    m = r.count(r.end - r.pos)
    text = r.bytes(r.uint())
    try:
        more = text.decode("utf-8").split("\n") if m else []
    except UnicodeDecodeError:
        raise PackError("segment table: ids are not UTF-8") from None
    if len(more) != m:
        raise PackError(f"segment table: {len(more)} ids for {m}")
    r.done()
    ids += more
    if len(set(ids)) != len(ids):
        raise PackError("segment table: an id appears twice")
    return ids


# -- hourly threshold profiles -----------------------------------------------------------

def encode_profiles(rows, hours: int) -> bytes:
    """``rows`` (sequences of ``hours`` ints 0..65535) -> the lzma block.

    Inside: varint count of the rows, then one varint per row (0: a new profile, j + 1: the
    same as the j-th new profile), then the new profiles' codes as zigzag deltas over the hours
    modulo 2**16 (exact for uint16), 16 bits each, low bytes of all of them then high bytes
    (lzma finds the small high bytes' runs; the car reads the planes with C-level slicing).
    """
    refs = bytearray()
    seen: dict[tuple, int] = {}
    deltas: list[int] = []
    for row in rows:
        row = tuple(int(v) for v in row)
        if len(row) != hours or not all(0 <= v <= 0xFFFF for v in row):
            raise ValueError(f"a profile must be {hours} codes in 0..65535")
        j = seen.get(row)
        put_uint(refs, 0 if j is None else j + 1)
        if j is None:
            seen[row] = len(seen)
            prev = 0
            for v in row:
                d = (v - prev + 0x8000) % 0x10000 - 0x8000  # signed 16-bit wrap
                deltas.append(zigzag(d))
                prev = v
    words = array("H", deltas)
    if sys.byteorder == "big":
        words.byteswap()
    raw = words.tobytes()
    out = bytearray()
    put_uint(out, len(refs))
    out += refs + raw[0::2] + raw[1::2]
    return lzma.compress(bytes(out), format=lzma.FORMAT_XZ, check=lzma.CHECK_NONE, preset=9 | lzma.PRESET_EXTREME)


def decode_profiles(data: bytes, n: int, hours: int) -> array:
    """The ``n * hours`` codes (row-major, ``array('H')``) of a block from :func:`encode_profiles`."""
    cap = 10 + 5 * n + 2 * n * hours  # the largest the inner stream can be for n rows
    d = lzma.LZMADecompressor(format=lzma.FORMAT_XZ)
    try:
        raw = d.decompress(data, cap + 1)
    except lzma.LZMAError as e:
        raise PackError(f"threshold block does not decompress ({e})") from None
    if len(raw) > cap or not d.eof or d.unused_data:
        raise PackError("threshold block: bad length")
    r = Reader(raw, what="threshold block")
    refs_end = r.count(len(raw))
    refs_end += r.pos
    if refs_end > len(raw):
        raise PackError("threshold block truncated")
    refs = Reader(raw, r.pos, refs_end, "threshold block")
    ref = [refs.uint() for _ in range(n)]
    refs.done()
    planes = raw[refs_end:]
    k = sum(1 for j in ref if j == 0)
    if len(planes) != 2 * k * hours:
        raise PackError(f"threshold block: {len(planes)} bytes for {k} profiles")
    inter = bytearray(len(planes))
    inter[0::2], inter[1::2] = planes[:k * hours], planes[k * hours:]
    words = array("H")
    words.frombytes(bytes(inter))
    if sys.byteorder == "big":
        words.byteswap()
    deltas = [(v >> 1) ^ -(v & 1) for v in words]
    new: list[list[int]] = []
    out = array("H")
    for j in ref:
        if j:
            if j > len(new):
                raise PackError(f"threshold block: reference to profile {j - 1} of {len(new)}")
            out.extend(new[j - 1])
            continue
        base = len(new) * hours
        row = [v & 0xFFFF for v in accumulate(deltas[base:base + hours])]  # sums mod 2**16
        new.append(row)
        out.extend(row)
    return out
