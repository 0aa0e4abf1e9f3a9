"""CAN logs: read with python-can, decode with cantools, resample mapped signals to 1 Hz.

Formats by suffix (a trailing ``.gz`` is unpacked): candump ``.log`` (``candump -l``),
Vector ``.asc``, ``.blf``, PEAK ``.trc``. Frames whose id is not in the DBC are counted
(``frames_unknown``), not errors. Frames that fail to decode go to quarantine, one row per
(id, error) with the count and the first such frame, so a bus with a wrong DBC does not
write a million identical rows. A candump line that is not a frame is a quarantine row of
its own. A log that breaks off (truncated BLF, ...) keeps the frames before the break and
quarantines the rest as one row.
"""

from __future__ import annotations

import gzip
import io
import re
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import can
import numpy as np

from pipeline.errors import InputFileError, KerbError
from pipeline.ingest.signals import SignalMap
from pipeline.ingest.textio import Source, source_name

READERS = {".log": can.CanutilsLogReader, ".asc": can.ASCReader, ".blf": can.BLFReader, ".trc": can.TRCReader}

_CANDUMP = re.compile(
    r"^\(\d+(?:\.\d*)?\)\s+\S+\s+[0-9A-Fa-f]{1,8}#(?:#[0-9A-Fa-f])?(?:(?:[0-9A-Fa-f]{2})*|[Rr]\d{0,2})(?:\s+[RrTt])?$"
)


def load_dbc(path):
    """Load a DBC with cantools (KerbError naming the file when it cannot be read)."""
    import cantools

    try:
        return cantools.database.load_file(str(path), strict=False)
    except FileNotFoundError:
        raise InputFileError(path, "file not found") from None
    except Exception as e:  # cantools raises many parser types; all mean "not a usable DBC"
        raise InputFileError(path, f"not a readable DBC: {str(e).splitlines()[0] if str(e) else type(e).__name__}") from None


def can_format(name: str) -> str:
    """The log suffix (``.log``, ``.asc``, ``.blf``, ``.trc``), looking through ``.gz``."""
    suffixes = [s.lower() for s in Path(name).suffixes]
    if suffixes and suffixes[-1] == ".gz":
        suffixes = suffixes[:-1]
    if not suffixes or suffixes[-1] not in READERS:
        raise InputFileError(name, f"unknown CAN log format {''.join(Path(name).suffixes)!r} "
                                   f"(expected {', '.join(READERS)}, optionally .gz)")
    return suffixes[-1]


class _CandumpLines:
    """Text lines of a candump log with non-frame lines taken out (and remembered)."""

    def __init__(self, text, bad: list):
        self.text = text
        self.bad = bad

    def __iter__(self):
        for n, line in enumerate(self.text, start=1):
            s = line.strip()
            if not s:
                continue
            if _CANDUMP.match(s):
                yield s
            else:
                self.bad.append((n, "not a candump frame line", s[:500]))

    def close(self):
        self.text.close()


def iter_frames(source: Source, fmt: str | None, bad: list) -> Iterator[can.Message]:
    """Yield python-can Messages; unusable lines/tails are appended to ``bad``.

    Parameters
    ----------
    source : path or binary file object
    fmt : str, optional
        ``.log``/``.asc``/``.blf``/``.trc``; from the name when None.
    bad : list
        Receives (row_number, reason, raw) quarantine rows.
    """
    name = source_name(source)
    fmt = fmt or can_format(name)
    own = isinstance(source, (str, Path))
    try:
        raw = open(source, "rb") if own else source
    except OSError as e:
        raise InputFileError(name, f"cannot open: {e.strerror or e}") from None
    head = raw.read(2)
    raw.seek(0)
    binary = gzip.GzipFile(fileobj=raw) if head == b"\x1f\x8b" else raw
    n = 0
    try:
        if fmt == ".blf":
            reader = can.BLFReader(binary)
        else:
            text = io.TextIOWrapper(binary, encoding="utf-8", errors="replace", newline=None)
            if fmt == ".log":
                reader = can.CanutilsLogReader(_CandumpLines(text, bad))
            elif fmt == ".asc":  # absolute times (from the "date" header), like every other format
                reader = can.ASCReader(text, relative_timestamp=False)
            else:
                reader = READERS[fmt](text)
        for msg in reader:
            n += 1
            yield msg
        if fmt == ".blf":
            # python-can stops quietly at a cut-off BLF; its header knows how much there was.
            expected = getattr(reader, "object_count", 0) or 0
            if n < expected:
                bad.append((n + 1, f"BLF truncated: header announces {expected} objects, only {n} readable "
                                   f"(file {getattr(reader, 'file_size', '?')} bytes when whole)", None))
    except Exception as e:  # python-can readers raise many types on corrupt input
        if isinstance(e, KerbError):
            raise
        if n == 0 and not bad:
            raise InputFileError(name, f"not a readable {fmt} CAN log: {str(e).splitlines()[0] if str(e) else type(e).__name__}") from None
        bad.append((n + 1, f"log unreadable from frame {n + 1} on: {type(e).__name__}: {str(e)[:200]}", None))
    finally:
        if own:
            raw.close()


@dataclass
class Decoded:
    """Counts and mapped samples of one CAN log."""

    frames_read: int = 0
    frames_decoded: int = 0
    frames_unknown: int = 0
    frames_failed: int = 0
    frames_other_channel: int = 0
    failures: dict = field(default_factory=dict)  # (id, error) -> [count, first frame no, raw]
    samples: dict = field(default_factory=dict)   # quantity -> ([t], [v])


def decode_frames(frames, db, smap: SignalMap) -> Decoded:
    """Decode every frame of a known id; collect the mapped quantities' samples."""
    out = Decoded()
    by_id = {m.frame_id: m for m in db.messages}
    wanted = smap.by_message()
    wanted_id = {m.frame_id: wanted[m.name] for m in db.messages if m.name in wanted}
    samples = {q: ([], []) for q in smap.signals}
    channels = set(smap.channels) if smap.channels else None
    off = smap.time_offset_s
    for msg in frames:
        out.frames_read += 1
        if channels is not None and str(msg.channel) not in channels:
            out.frames_other_channel += 1
            continue
        if msg.is_error_frame or msg.is_remote_frame:
            out.frames_unknown += 1
            continue
        m = by_id.get(msg.arbitration_id)
        if m is None:
            out.frames_unknown += 1
            continue
        try:
            values = m.decode(bytes(msg.data), decode_choices=False, scaling=True)
        except Exception as e:  # cantools DecodeError, struct/bitstruct errors on short data
            out.frames_failed += 1
            key = (msg.arbitration_id, f"{type(e).__name__}: {str(e)[:160]}")
            f = out.failures.get(key)
            if f is None:
                out.failures[key] = [1, out.frames_read,
                                     f"({msg.timestamp:.6f}) {msg.channel} {msg.arbitration_id:03X}#{bytes(msg.data).hex().upper()}"]
            else:
                f[0] += 1
            continue
        out.frames_decoded += 1
        for sig, q in wanted_id.get(msg.arbitration_id, ()):
            v = values.get(sig)
            if v is not None:
                samples[q][0].append(msg.timestamp + off)
                samples[q][1].append(float(v))
    out.samples = {q: (np.asarray(t, dtype=float), np.asarray(v, dtype=float)) for q, (t, v) in samples.items()}
    return out


def failure_rows(dec: Decoded, db) -> list[tuple[int, str, str]]:
    """One quarantine row per (frame id, decode error)."""
    rows = []
    for (fid, err), (count, first, raw) in sorted(dec.failures.items(), key=lambda kv: kv[1][1]):
        try:
            mname = db.get_message_by_frame_id(fid).name
        except KeyError:
            mname = "?"
        rows.append((first, f"{count} frame(s) of id 0x{fid:X} ({mname}) failed to decode: {err}", raw))
    return rows
