"""CAN logs: read (numpy for candump, python-can otherwise), decode against a cantools DBC.

Formats by suffix (a trailing ``.gz`` is unpacked): candump ``.log`` (``candump -l``),
Vector ``.asc``, ``.blf``, PEAK ``.trc``. Decoding is vectorised per arbitration id
(:mod:`pipeline.ingest.can.decode`), bit-identical to cantools frame by frame. Frames whose id is not in the DBC are counted
(``frames_unknown``), not errors. Frames that fail to decode go to quarantine, one row per
(id, error) with the count and the first such frame, so a bus with a wrong DBC does not
write a million identical rows. A candump line that is not a frame is a quarantine row of
its own. A log that breaks off (truncated BLF, ...) keeps the frames before the break and
quarantines the rest as one row.
"""

from __future__ import annotations

import io
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import can
import numpy as np

from pipeline.errors import InputFileError, KerbError
from pipeline.ingest.can.candump import CANDUMP_LINE, parse_candump
from pipeline.ingest.can.decode import FrameArrays, decode_arrays, frames_from_messages
from pipeline.ingest.signals import SignalMap
from pipeline.ingest.textio import Source, bad_line_reason, open_binary, source_name

#: Largest candump log (decompressed) parsed whole by the numpy path; larger ones stream
#: through python-can, so memory stays bounded whatever the file.
FAST_PATH_MAX_BYTES = 64 * 1024 ** 2

READERS = {".log": can.CanutilsLogReader, ".asc": can.ASCReader, ".blf": can.BLFReader, ".trc": can.TRCReader}

def load_dbc(path):
    """Load a DBC with cantools (KerbError naming the file when it cannot be read)."""
    # cantools: start-up time; only DBC work needs it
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
            if CANDUMP_LINE.match(s):
                yield s
            else:
                self.bad.append((n, bad_line_reason(s, "not a candump frame line"), s[:500]))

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
    with open_binary(source, lines=fmt != ".blf") as binary:  # capped size and line length
        yield from _iter_open(binary, name, fmt, bad)


def _iter_open(binary, name: str, fmt: str, bad: list) -> Iterator[can.Message]:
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


def read_frames(source: Source, fmt: str | None, bad: list) -> FrameArrays:
    """All frames of a log as columns; unusable lines/tails are appended to ``bad``.

    candump logs go through the whole-file numpy parser (:mod:`pipeline.ingest.can.candump`);
    other formats, and candump files that parser hands back, through python-can
    (:func:`iter_frames`). Both give the same frames and the same quarantine rows.
    """
    name = source_name(source)
    fmt = fmt or can_format(name)
    if fmt == ".log":
        raw = _read_head(source, FAST_PATH_MAX_BYTES)
        if raw is not None:
            fast_bad: list = []
            fa = parse_candump(raw, fast_bad)
            if fa is not None:
                bad.extend(fast_bad)
                return fa
    return frames_from_messages(iter_frames(source, fmt, bad))


def _read_head(source: Source, cap: int) -> bytes | None:
    """The whole (decompressed, line-capped) log if it is at most ``cap`` bytes, else None.

    None also for a gzip stream that breaks: python-can's path reports it exactly.
    """
    pos = None if isinstance(source, (str, Path)) else source.tell()
    try:
        with open_binary(source) as f:
            raw = f.read(cap + 1)
    except InputFileError as e:
        if "cannot read after" not in str(e):
            raise
        raw = None
    finally:
        if pos is not None:
            source.seek(pos)
    return raw if raw is not None and len(raw) <= cap else None


def decode_frames(frames, db, smap: SignalMap) -> Decoded:
    """Decode every frame of a known id; collect the mapped quantities' samples.

    Parameters
    ----------
    frames : FrameArrays or iterable of can.Message
    db : cantools.database.Database
    smap : SignalMap
    """
    fa = frames if isinstance(frames, FrameArrays) else frames_from_messages(frames)
    return decode_arrays(fa, db, smap, Decoded())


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
