"""Fast candump ``-l`` parsing: the whole file at once with numpy instead of line by line.

The common line ``(1736070000.123456) can0 1C4#0011223344556677`` is parsed column-wise
(byte classes, field boundaries, hex nibbles) into :class:`FrameArrays`. Lines that are not of
that exact shape are looked at one by one with the same rule as the python-can path
(:data:`CANDUMP_LINE`): blank lines are skipped, a line the rule rejects is
a quarantine row (same line number, same text). A line the rule accepts but the fast shape
does not (remote or CAN FD frames, ``R``/``T`` direction flags, odd spacing, non-ASCII
digits, carriage returns) sends the whole file to python-can, so both paths always agree.

Numbers come out exactly as python-can makes them: a timestamp ``N/10^k`` with ``N < 2^53``
is the correctly rounded value of the decimal, i.e. ``float(text)``; longer ones are parsed
by ``float`` itself.
"""

from __future__ import annotations

import re

import numpy as np

from pipeline.ingest.can.decode import ERROR_FRAME, FrameArrays
from pipeline.ingest.textio import bad_line_reason

#: One candump frame line, ``(time) channel ID#DATA`` (also ``ID##F...`` CAN FD, ``ID#R`` remote
#: frames): the rule both readers apply, this whole-file parser and python-can's line stream.
CANDUMP_LINE = re.compile(
    r"^\(\d+(?:\.\d*)?\)\s+\S+\s+[0-9A-Fa-f]{1,8}#(?:#[0-9A-Fa-f])?(?:(?:[0-9A-Fa-f]{2})*|[Rr]\d{0,2})(?:\s+[RrTt])?$"
)

#: Lines parsed per numpy pass (bounds the temporary (lines x width) byte matrices).
CHUNK_LINES = 1 << 18
_PAD = 8  # zero bytes before the buffer, so the 8-wide id window never starts before it
_TS_W, _CH_W = 32, 24  # widest timestamp / channel field taken by the fast path

_HEX = np.full(256, 255, dtype=np.uint8)
for _i, _c in enumerate(b"0123456789"):
    _HEX[_c] = _i
for _i, _c in enumerate(b"abcdef"):
    _HEX[_c] = 10 + _i
    _HEX[_c - 32] = 10 + _i

CAN_ERR_FLAG, CAN_ERR_BUSERROR = 0x20000000, 0x00000080


def _gather(win: np.ndarray, start: np.ndarray, w: int) -> np.ndarray:
    """(n, w) bytes buf[start : start + w] (``win``: see _windows); callers mask by field width."""
    return win[start + _PAD, :w]


def _windows(buf: np.ndarray) -> np.ndarray:
    """Row i + _PAD = buf[i : i + 32] (a strided view over a padded copy: no index matrices)."""
    padded = np.concatenate([np.zeros(_PAD, dtype=np.uint8), buf, np.zeros(_TS_W, dtype=np.uint8)])
    return np.lib.stride_tricks.sliding_window_view(padded, _TS_W)


class _Slow(Exception):
    """The file needs the python-can path."""


def parse_candump(raw: bytes, bad: list) -> FrameArrays | None:
    """Parse a candump log; None when python-can must read it (see the module docstring).

    Parameters
    ----------
    raw : bytes
        The whole (unpacked) file.
    bad : list
        Receives ``(line_number, reason, text)`` quarantine rows (only when not None is returned).
    """
    if b"\r" in raw:  # universal newlines would split lines differently: leave it to TextIOWrapper
        return None
    buf = np.frombuffer(raw, dtype=np.uint8)
    nl = np.flatnonzero(buf == 10)
    starts = np.concatenate([[0], nl + 1]).astype(np.int64)
    ends = np.concatenate([nl, [len(buf)]]).astype(np.int64)
    if len(starts) and starts[-1] == len(buf):
        starts, ends = starts[:-1], ends[:-1]
    rows_bad: list = []
    try:
        parts = [_chunk(buf, raw, starts[i:i + CHUNK_LINES], ends[i:i + CHUNK_LINES], i, rows_bad)
                 for i in range(0, len(starts), CHUNK_LINES)]
    except _Slow:
        return None
    bad.extend(rows_bad)
    return _concat(parts)


def _chunk(buf, raw, starts, ends, first_line, rows_bad) -> dict:
    n = len(starts)
    ok = np.ones(n, dtype=bool)
    if n == 0:
        return _empty()
    win = _windows(buf)
    lo, hi = int(starts[0]), int(ends[-1])
    seg = buf[lo:hi]
    # Byte classes over the chunk: printable ASCII only, exactly two spaces and one '#'.
    rel = starts - lo

    def per_line(pos: np.ndarray) -> np.ndarray:
        return np.bincount(np.searchsorted(rel, pos, "right") - 1, minlength=n)

    odd = np.flatnonzero((seg < 32) | (seg > 126))
    odd = odd[seg[odd] != 10]
    if len(odd):
        ok &= per_line(odd) == 0
    sp = np.flatnonzero(seg == 32)
    ok &= per_line(sp) == 2
    hs = np.flatnonzero(seg == 35)
    ok &= per_line(hs) == 1
    ok &= (ends - starts) >= 9
    # First space / '#' of each line (only meaningful where the counts above hold).
    s1 = lo + sp[np.minimum(np.searchsorted(sp, starts - lo), max(len(sp) - 1, 0))] if len(sp) else starts
    s2 = lo + sp[np.minimum(np.searchsorted(sp, starts - lo) + 1, max(len(sp) - 1, 0))] if len(sp) else starts
    h = lo + hs[np.minimum(np.searchsorted(hs, starts - lo), max(len(hs) - 1, 0))] if len(hs) else starts
    ok &= (s2 > s1) & (h > s2 + 1)
    ok &= buf[starts] == 40  # '('
    ok &= buf[np.maximum(s1 - 1, 0)] == 41  # ')'
    ts_w = s1 - starts - 2
    ch_w = s2 - s1 - 1
    id_w = h - s2 - 1
    da_w = ends - h - 1
    ok &= (ts_w >= 1) & (ts_w <= _TS_W) & (ch_w >= 1) & (ch_w <= _CH_W) & (id_w >= 1) & (id_w <= 8)
    ok &= (da_w >= 0) & (da_w <= 16) & (da_w % 2 == 0)
    # Timestamp: digits, at most one '.', a digit first.
    wts = int(ts_w[ok].max()) if ok.any() else 1
    ts = _gather(win, starts + 1, wts)
    cols = np.arange(wts)[None, :]
    inside = cols < ts_w[:, None]
    dig = (ts >= 48) & (ts <= 57) & inside
    dot = (ts == 46) & inside
    ok &= ~np.any(inside & ~dig & ~dot, axis=1)
    ok &= dot.sum(axis=1) <= 1
    ok &= dig[:, 0]
    # Id and payload: hex digits.
    idn = _HEX[_gather(win, h - 8, 8)]  # right-aligned: the id ends at '#'
    id_in = np.arange(8)[None, :] >= (8 - id_w)[:, None]
    ok &= ~np.any(id_in & (idn == 255), axis=1)
    dan = _HEX[_gather(win, h + 1, 16)]
    ok &= ~np.any((np.arange(16)[None, :] < da_w[:, None]) & (dan == 255), axis=1)

    for i in np.flatnonzero(~ok).tolist():  # the rare other lines: the python-can path's rule
        s = raw[int(starts[i]):int(ends[i])].decode("utf-8", errors="replace").strip()
        if not s:
            continue
        if CANDUMP_LINE.match(s):
            raise _Slow()
        rows_bad.append((first_line + i + 1, bad_line_reason(s, "not a candump frame line"), s[:500]))

    g = np.flatnonzero(ok)
    ts, ts_w, dig, dot = ts[g], ts_w[g], dig[g], dot[g]
    t = _timestamps(ts, ts_w, dig, dot)
    idn = np.where(id_in[g], idn[g], 0).astype(np.int64)
    can_id = np.zeros(len(g), dtype=np.int64)
    for j in range(8):
        can_id = (can_id << 4) | idn[:, j]
    dan = dan[g]
    nbytes = (da_w[g] // 2).astype(np.int16)
    data = np.zeros((len(g), 8), dtype=np.uint8)
    for j in range(8):
        use = j < nbytes
        data[:, j] = np.where(use, (dan[:, 2 * j] << 4) | dan[:, 2 * j + 1], 0)
    chb = _gather(win, s1[g] + 1, _CH_W)
    chb = np.where(np.arange(_CH_W)[None, :] < ch_w[g][:, None], chb, 0).astype(np.uint8)
    err = ((can_id & CAN_ERR_FLAG) != 0) & ((can_id & CAN_ERR_BUSERROR) != 0)
    return {"t": t, "chan": chb, "ids": can_id, "err": err, "dlc": nbytes, "data": data}


def _timestamps(ts, ts_w, dig, dot) -> np.ndarray:
    """float(text) of each timestamp field, vectorised where that is exact."""
    n = len(ts)
    if n and (ts_w == ts_w[0]).all() and (dot == dot[0]).all() and (dig == dig[0]).all():
        # One layout for the whole chunk (the normal case): digit columns in place-value order.
        cols = np.flatnonzero(dig[0])
        frac = int(ts_w[0] - np.argmax(dot[0]) - 1) if dot[0].any() else 0
        if len(cols) <= 18 and frac <= 22:
            mant = np.zeros(n, dtype=np.int64)
            for j in cols.tolist():
                mant = mant * 10 + (ts[:, j].astype(np.int64) - 48)
            if (mant < (1 << 53)).all():
                return mant.astype(np.float64) / (10.0 ** frac)
    vals = np.where(dig, ts.astype(np.int64) - 48, 0)
    has_dot = dot.any(axis=1)
    frac_digits = np.where(has_dot, ts_w - np.argmax(dot, axis=1) - 1, 0)
    # Place value of each digit = the number of digits right of it.
    right = np.cumsum(dig[:, ::-1], axis=1)[:, ::-1] - dig
    n_digits = right[:, 0] + dig[:, 0]
    exact = n_digits <= 18
    mant = (vals * _POW10[np.where(dig & exact[:, None], right, 0)]).sum(axis=1)
    exact &= (mant < (1 << 53)) & (frac_digits <= 22)
    t = mant.astype(np.float64) / np.power(10.0, np.where(exact, frac_digits, 0))
    for i in np.flatnonzero(~exact).tolist():
        t[i] = float(bytes(ts[i, : ts_w[i]]).decode("ascii"))
    return t


_POW10 = 10 ** np.arange(_TS_W, dtype=np.int64).clip(0, 18)


def _empty() -> dict:
    z = np.zeros(0, dtype=np.int64)
    return {"t": np.zeros(0), "chan": np.zeros((0, _CH_W), dtype=np.uint8), "ids": z, "err": np.zeros(0, bool),
            "dlc": np.zeros(0, np.int16), "data": np.zeros((0, 8), np.uint8)}


def _distinct_rows(m: np.ndarray) -> tuple[list[bytes], np.ndarray]:
    """Distinct rows of a (n, w) byte matrix and each row's index among them.

    A log has one or two channels: peel them off one at a time (linear) instead of sorting
    n strings; many distinct values fall back to np.unique.
    """
    code = np.full(len(m), -1, dtype=np.int64)
    names: list[bytes] = []
    left = np.arange(len(m))
    while len(left) and len(names) < 8:
        first = m[left[0]]
        same = (m[left] == first).all(axis=1)
        code[left[same]] = len(names)
        names.append(bytes(first).rstrip(b"\0"))
        left = left[~same]
    if len(left):
        rest, inv = np.unique(np.ascontiguousarray(m[left]).view(f"S{m.shape[1]}").ravel(), return_inverse=True)
        code[left] = len(names) + inv
        names += [bytes(b) for b in rest.tolist()]
    return names, code


def _concat(parts: list[dict]) -> FrameArrays:
    if not parts:
        parts = [_empty()]
    cat = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    names, code = _distinct_rows(cat["chan"])
    channels = []
    for b in names:
        s = b.decode("ascii")
        channels.append(str(int(s)) if s.isdigit() else s)  # python-can: a digit channel is an int
    err = cat["err"]
    code = code.astype(np.int32)
    if err.any():  # python-can's error frames carry no channel and id 0
        if "None" not in channels:
            channels.append("None")
        code[err] = channels.index("None")
    ids = np.where(err, 0, cat["ids"] & 0x1FFFFFFF)
    dlc = np.where(err, 0, cat["dlc"]).astype(np.int16)
    data = np.where(err[:, None], 0, cat["data"]).astype(np.uint8)
    flags = np.where(err, ERROR_FRAME, 0).astype(np.uint8)
    return FrameArrays(cat["t"], code, channels, ids, flags, dlc, data)
