"""Vectorised DBC decoding: all frames of one arbitration id at once, with numpy.

cantools decodes one frame per call (~10 µs); a vehicle-year of CAN is millions of frames.
Here the frames are columns (:class:`FrameArrays`) and each wanted signal of a message is
one shift-and-mask over every frame of that id, driven by the cantools definitions (start
bit, length, byte order, signedness, scale, offset). The arithmetic follows cantools'
``decode_data`` step for step (payload trimmed to the DBC length, the same bit numbering,
the same int/float promotion in ``raw * scale + offset``), so the values are bit-identical;
``tests/test_ingest_can.py`` checks that on the real RAV4 log and on fuzzed DBCs/frames.

cantools itself still decodes, frame by frame, what the vector path does not cover:
multiplexed and container messages, float signals, messages longer than 8 bytes, 64-bit
signals, and every frame shorter than its message (those fail, and the cantools error text
goes to quarantine unchanged).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Flag bits of FrameArrays.flags.
ERROR_FRAME = 1
REMOTE_FRAME = 2


@dataclass
class FrameArrays:
    """CAN frames as columns (file order).

    Attributes
    ----------
    t : float64 (n,)
        Timestamps as the reader gives them (s).
    chan : int32 (n,)
        Index into ``channels``.
    channels : list of str
        ``str(msg.channel)`` of python-can (``"None"`` for error frames).
    ids : int64 (n,)
        Arbitration id (29 bits).
    flags : uint8 (n,)
        ERROR_FRAME / REMOTE_FRAME bits.
    dlc : int16 (n,)
        Payload bytes present.
    data : uint8 (n, w), w >= 8
        Payload, zero beyond ``dlc``.
    """

    t: np.ndarray
    chan: np.ndarray
    channels: list
    ids: np.ndarray
    flags: np.ndarray
    dlc: np.ndarray
    data: np.ndarray

    def __len__(self) -> int:
        return len(self.t)

    def raw_text(self, i: int) -> str:
        """Frame ``i`` in candump notation (the quarantine row's raw field)."""
        payload = bytes(self.data[i, : self.dlc[i]]).hex().upper()
        return f"({self.t[i]:.6f}) {self.channels[self.chan[i]]} {int(self.ids[i]):03X}#{payload}"


def frames_from_messages(frames) -> FrameArrays:
    """Collect python-can Messages into :class:`FrameArrays` (for the non-candump readers)."""
    t, chan, ids, flags, dlc, payloads = [], [], [], [], [], []
    codes: dict[str, int] = {}
    for msg in frames:
        t.append(msg.timestamp)
        chan.append(codes.setdefault(str(msg.channel), len(codes)))
        ids.append(msg.arbitration_id)
        flags.append((ERROR_FRAME if msg.is_error_frame else 0) | (REMOTE_FRAME if msg.is_remote_frame else 0))
        b = bytes(msg.data) if msg.data is not None else b""
        dlc.append(len(b))
        payloads.append(b)
    w = max([8] + dlc)
    data = np.zeros((len(payloads), w), dtype=np.uint8)
    for i, b in enumerate(payloads):
        if b:
            data[i, : len(b)] = np.frombuffer(b, dtype=np.uint8)
    return FrameArrays(np.asarray(t, dtype=np.float64), np.asarray(chan, dtype=np.int32), list(codes),
                       np.asarray(ids, dtype=np.int64), np.asarray(flags, dtype=np.uint8),
                       np.asarray(dlc, dtype=np.int16), data)


# -- one signal -------------------------------------------------------------------------------
def _linear(conv):
    """(scale, offset) of a cantools conversion the vector path reproduces exactly, else None."""
    # cantools: start-up time; only DBC work needs it
    from cantools.database import conversion as cv

    if isinstance(conv, cv.NamedSignalConversion):  # decode_choices=False: the inner conversion
        conv = conv._conversion
    if conv.is_float:
        return None
    if type(conv) is cv.IdentityConversion:
        return 1, 0
    if type(conv) in (cv.LinearIntegerConversion, cv.LinearConversion):
        return conv.scale, conv.offset
    return None


def _exact_int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def signal_plan(sig, length_bytes: int):
    """How to extract ``sig`` from a message of ``length_bytes`` bytes, or None (use cantools).

    Returns
    -------
    tuple or None
        ``(byte_order, shift, length, signed, scale, offset)``.
    """
    lin = _linear(sig.conversion)
    if lin is None or length_bytes > 8 or not 1 <= sig.length <= 62:
        return None
    scale, offset = lin
    if not all(_exact_int(v) or isinstance(v, float) for v in (scale, offset)):
        return None
    if _exact_int(scale) and abs(scale).bit_length() + sig.length > 62:
        return None  # the integer product could overflow int64; cantools uses big ints
    if _exact_int(scale) and _exact_int(offset) and abs(offset).bit_length() > 61:
        return None
    nbits = 8 * length_bytes
    if sig.byte_order == "little_endian":
        shift = sig.start
        if shift + sig.length > nbits:
            return None
    else:
        # cantools' sawtooth_to_network_bitnum: big-endian bit index of the MSB
        msb = 8 * (sig.start // 8) + (7 - sig.start % 8)
        shift = nbits - (msb + sig.length)
        if shift < 0:
            return None
    return sig.byte_order, shift, sig.length, bool(sig.is_signed), scale, offset


def _words(data: np.ndarray, length_bytes: int) -> tuple[np.ndarray, np.ndarray]:
    """Big- and little-endian integers of the first ``length_bytes`` bytes of every row."""
    be = np.zeros(len(data), dtype=np.uint64)
    le = np.zeros(len(data), dtype=np.uint64)
    for j in range(length_bytes):
        col = data[:, j].astype(np.uint64)
        be |= col << np.uint64(8 * (length_bytes - 1 - j))
        le |= col << np.uint64(8 * j)
    return be, le


def extract(plan, be: np.ndarray, le: np.ndarray) -> np.ndarray:
    """Scaled float64 values of one signal (``plan`` from :func:`signal_plan`)."""
    order, shift, length, signed, scale, offset = plan
    word = le if order == "little_endian" else be
    raw = ((word >> np.uint64(shift)) & np.uint64((1 << length) - 1)).astype(np.int64)
    if signed:
        raw = np.where(raw >= (1 << (length - 1)), raw - (1 << length), raw)
    # Python's raw * scale + offset: int * int stays int, anything with a float is float.
    prod = raw * np.int64(scale) if _exact_int(scale) else raw.astype(np.float64) * scale
    if prod.dtype == np.int64 and _exact_int(offset):
        return (prod + np.int64(offset)).astype(np.float64)
    return prod.astype(np.float64) + float(offset)


# -- a whole log ------------------------------------------------------------------------------
def _message_plans(m, wanted: list[tuple[str, str]]):
    """[(signal, quantity, plan)] for the vector path, or None when cantools must decode ``m``."""
    if m.is_multiplexed() or m.is_container or m.length > 8:
        return None
    try:  # a codec cantools cannot build (overlapping signals, ...) fails on every frame
        m.decode(bytes(m.length), decode_choices=False, scaling=True)
    except Exception:
        return None
    names = {s.name: s for s in m.signals}
    out = []
    for sig, q in wanted:
        if sig not in names:
            continue  # another message with the same id carries it (cantools would not find it either)
        plan = signal_plan(names[sig], m.length)
        if plan is None:
            return None
        out.append((sig, q, plan))
    return out


def decode_arrays(fa: FrameArrays, db, smap, out):
    """Decode ``fa`` against ``db`` into ``out`` (a :class:`pipeline.ingest.can.read.Decoded`).

    Same counts, failures and samples as decoding frame by frame with cantools (see the
    module docstring for what still goes through cantools).
    """
    n = len(fa)
    out.frames_read = n
    by_id = {m.frame_id: m for m in db.messages}
    wanted = smap.by_message()
    wanted_id = {m.frame_id: wanted[m.name] for m in db.messages if m.name in wanted}
    off = smap.time_offset_s
    keep = np.ones(n, dtype=bool)
    if smap.channels:
        ok_codes = [i for i, c in enumerate(fa.channels) if c in set(smap.channels)]
        other = ~np.isin(fa.chan, ok_codes)
        out.frames_other_channel = int(other.sum())
        keep &= ~other
    special = keep & (fa.flags != 0)
    keep &= ~special
    known = keep & np.isin(fa.ids, np.fromiter(by_id, dtype=np.int64, count=len(by_id)))
    out.frames_unknown = int(special.sum() + (keep & ~known).sum())
    parts: dict[str, list] = {q: [] for q in smap.signals}
    rows_known = np.flatnonzero(known)
    order = np.argsort(fa.ids[rows_known], kind="stable")
    rows_sorted = rows_known[order]
    uniq, starts = np.unique(fa.ids[rows_sorted], return_index=True)
    bounds = list(starts) + [len(rows_sorted)]
    for k, fid in enumerate(uniq.tolist()):
        rows = rows_sorted[bounds[k]:bounds[k + 1]]  # ascending frame order (stable sort)
        m = by_id[fid]
        want = wanted_id.get(fid, [])
        plans = _message_plans(m, want)
        if plans is None:
            slow = rows
        else:
            full = fa.dlc[rows] >= m.length
            slow = rows[~full]  # short frames: cantools raises, its message goes to quarantine
            vec = rows[full]
            out.frames_decoded += len(vec)
            if len(vec) and plans:
                be, le = _words(fa.data[vec], m.length)
                tv = fa.t[vec] + off
                for _sig, q, plan in plans:
                    parts[q].append((vec, tv, extract(plan, be, le)))
        if len(slow):
            _decode_slow(fa, m, want, slow, off, out, parts)
    out.samples = {}
    for q, chunks in parts.items():
        if not chunks:
            out.samples[q] = (np.zeros(0), np.zeros(0))
            continue
        idx = np.concatenate([c[0] for c in chunks])
        o = np.argsort(idx, kind="stable")
        out.samples[q] = (np.concatenate([c[1] for c in chunks])[o], np.concatenate([c[2] for c in chunks])[o])
    return out


def _decode_slow(fa: FrameArrays, m, want, rows, off: float, out, parts) -> None:
    """cantools, one frame at a time (rows in frame order)."""
    got = {q: ([], [], []) for _s, q in want}
    for r in rows.tolist():
        try:
            values = m.decode(bytes(fa.data[r, : fa.dlc[r]]), decode_choices=False, scaling=True)
        except Exception as e:  # cantools DecodeError, struct/bitstruct errors on short data
            out.frames_failed += 1
            key = (int(fa.ids[r]), f"{type(e).__name__}: {str(e)[:160]}")
            f = out.failures.get(key)
            if f is None:
                out.failures[key] = [1, r + 1, fa.raw_text(r)]
            else:
                f[0] += 1
            continue
        out.frames_decoded += 1
        for sig, q in want:
            v = values.get(sig)
            if v is not None:
                got[q][0].append(r)
                got[q][1].append(fa.t[r] + off)
                got[q][2].append(float(v))
    for q, (i, t, v) in got.items():
        if i:
            parts[q].append((np.asarray(i, dtype=np.int64), np.asarray(t, dtype=np.float64),
                             np.asarray(v, dtype=np.float64)))
