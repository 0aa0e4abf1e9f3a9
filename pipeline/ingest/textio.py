"""Reading input files as streams: gzip sniffing, hard caps, and chunked, row-numbered CSV.

Readers take a path or an open binary file object (``io.BytesIO`` works), so they can be
fuzzed in memory. CSV is read with the standard ``csv`` module rather than a bulk parser
because every row must keep its line number and a malformed row must come out as a
quarantine row, not be skipped or abort the file.

Every byte a reader sees comes through :class:`CappedStream` (via :func:`open_binary`), so
no input can take the machine down, whatever the reader does with it:

* at most :attr:`Limits.max_decompressed_bytes` per file after decompression (a gzip bomb
  ends in one error line; ``[ingest] max_decompressed_mb`` in ``kerb.toml``);
* no line longer than :attr:`Limits.max_line_bytes`: such a line is replaced by
  :data:`OVERLONG` (the reader quarantines that one line and goes on), so a file without a
  newline never becomes one huge string;
* CSV headers of more than :attr:`Limits.max_columns` columns are refused, longer records
  quarantined.
"""

from __future__ import annotations

import csv
import gzip
import io
import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path

from pipeline.errors import InputFileError
from pipeline.safeio import open_input

Source = str | os.PathLike | io.IOBase

#: Rows per chunk: bounds memory whatever the file size.
CHUNK_ROWS = 100_000

#: What a reader sees instead of a line over the cap (no reader parses it as data).
OVERLONG = b"#kerb: line longer than the line cap - not read"  # no delimiter in it: one field


def bad_line_reason(text: str, default: str) -> str:
    """The quarantine reason of an unparsable line: says so when it was a line over the cap."""
    return f"line longer than {LIMITS.max_line_bytes} bytes (not read)" if text.startswith(OVERLONG.decode()) else default


@dataclass(frozen=True)
class Limits:
    """Caps on what one input file may make a reader hold (see the module docstring)."""

    max_decompressed_bytes: int = 2 * 1024 ** 3
    max_line_bytes: int = 1024 ** 2
    max_columns: int = 4096


LIMITS = Limits()


@contextmanager
def limits(**changes):
    """Change :data:`LIMITS` for the block (the nightly applies ``[ingest]`` of kerb.toml)."""
    global LIMITS
    old = LIMITS
    LIMITS = replace(old, **{k: int(v) for k, v in changes.items() if v is not None})
    try:
        yield LIMITS
    finally:
        LIMITS = old


class CappedStream(io.RawIOBase):
    """A binary stream passing ``inner`` through with the caps of :class:`Limits`.

    ``lines=True`` (text formats): only whole lines are handed on; a line growing past the
    line cap is dropped up to its newline and :data:`OVERLONG` is handed on in its place.
    The bytes held back never exceed the line cap plus one read block.
    """

    BLOCK = 256 * 1024

    def __init__(self, inner, name: str, lines: bool, lim: Limits | None = None):
        self.inner, self.name, self.lines = inner, name, lines
        self.lim = lim or LIMITS
        self.total = 0          # bytes read from inner (decompressed)
        self.out = b""          # ready to hand on
        self.tail = b""         # an incomplete line (lines=True)
        self.skipping = False   # inside an overlong line, dropping bytes up to its newline
        self.eof = False
        self.overlong = 0

    def readable(self) -> bool:
        return True

    def _fill(self) -> None:
        try:
            # a block is never longer than the line cap, so only the line crossing blocks can be over it
            block = self.inner.read(min(self.BLOCK, self.lim.max_line_bytes))
        except (OSError, EOFError, gzip.BadGzipFile) as e:
            raise InputFileError(self.name, f"cannot read after {self.total} bytes: {e}") from None
        if not block:
            self.eof = True
            if self.lines and self.tail and not self.skipping:
                self.out += self.tail
            self.tail = b""
            return
        self.total += len(block)
        if self.total > self.lim.max_decompressed_bytes:
            raise InputFileError(self.name, f"more than {self.lim.max_decompressed_bytes} bytes after decompression "
                                            "(the per-file cap, [ingest] max_decompressed_mb); not ingested")
        if not self.lines:
            self.out += block
            return
        if self.skipping:
            nl = block.find(b"\n")
            if nl < 0:
                return
            self.skipping = False
            block = block[nl + 1:]
        data = self.tail + block
        last = data.rfind(b"\n")
        head, self.tail = (b"", data) if last < 0 else (data[:last + 1], data[last + 1:])
        if head:
            first = head.find(b"\n")
            if first > self.lim.max_line_bytes:
                head = OVERLONG + head[first:]
                self.overlong += 1
        if len(self.tail) > self.lim.max_line_bytes:
            self.tail, self.skipping = b"", True
            self.overlong += 1
            head += OVERLONG + b"\n"
        self.out += head

    def readinto(self, b) -> int:
        while not self.out and not self.eof:
            self._fill()
        n = min(len(b), len(self.out))
        b[:n] = self.out[:n]
        self.out = self.out[n:]
        return n


def source_name(source: Source) -> str:
    """A printable name for error messages."""
    if isinstance(source, (str, os.PathLike)):
        return str(source)
    return getattr(source, "name", "<memory>")


@contextmanager
def open_binary(source: Source, lines: bool = True) -> Iterator[io.BufferedIOBase]:
    """Open a path (regular files only) or pass through a binary file object, gunzipping when it
    starts with the gzip magic; the stream handed out is capped (:class:`CappedStream`).

    ``lines=False`` for binary or XML formats: the size cap only, no line cap.
    """
    own = isinstance(source, (str, os.PathLike))
    if own:
        f, _ = open_input(source)
    else:
        f = source
    try:
        head = f.peek(2)[:2] if hasattr(f, "peek") else _peek(f, 2)
        inner = gzip.GzipFile(fileobj=f) if head == b"\x1f\x8b" else f
        yield io.BufferedReader(CappedStream(inner, source_name(source), lines), buffer_size=1 << 16)
    finally:
        if own:
            f.close()


def _peek(f, n: int) -> bytes:
    pos = f.tell()
    b = f.read(n)
    f.seek(pos)
    return b


def head_bytes(source: Source, n: int = 4096, lines: bool = True) -> bytes:
    """First ``n`` (decompressed) bytes of a source, leaving a file object where it was
    (``lines=False``: as they are, a binary format's first "line" may be over the line cap)."""
    pos = None if isinstance(source, (str, os.PathLike)) else source.tell()
    try:
        with open_binary(source, lines=lines) as f:
            return f.read(n)
    except (OSError, EOFError) as e:  # gzip with a bad body
        raise InputFileError(source_name(source), f"cannot read: {e}") from None
    finally:
        if pos is not None:
            source.seek(pos)


def sniff_delimiter(header_line: str) -> str:
    """The most frequent of , ; TAB | in the header line (comma when none)."""
    counts = {d: header_line.count(d) for d in (",", ";", "\t", "|")}
    best = max(counts, key=counts.get)
    return best if counts[best] > 0 else ","


def iter_csv_rows(source: Source) -> Iterator[tuple[int, list[str] | None, str | None]]:
    """Yield ``(line_number, fields, error)`` for every non-blank CSV record, header first.

    ``fields`` is None and ``error`` says why when the csv module refused the record.
    Undecodable bytes are replaced (U+FFFD) so the row fails validation instead of the file.
    """
    with open_binary(source) as fb:
        text = io.TextIOWrapper(fb, encoding="utf-8-sig", errors="replace", newline="")
        try:
            first = text.readline()
        except (OSError, EOFError) as e:
            raise InputFileError(source_name(source), f"cannot read: {e}") from None
        delim = sniff_delimiter(first)

        def lines():
            yield first
            yield from text

        reader = csv.reader(lines(), delimiter=delim)
        marker = OVERLONG.decode()
        while True:
            try:
                fields = next(reader)
            except StopIteration:
                return
            except csv.Error as e:
                yield reader.line_num, None, f"malformed CSV record: {e}"
                continue
            except (OSError, EOFError) as e:
                raise InputFileError(source_name(source), f"read failed after line {reader.line_num}: {e}") from None
            if not fields or (len(fields) == 1 and fields[0].strip() == ""):
                continue
            if fields[0].startswith(marker):
                yield reader.line_num, None, bad_line_reason(fields[0], "")
                continue
            if len(fields) > LIMITS.max_columns:
                yield reader.line_num, None, f"{len(fields)} fields (at most {LIMITS.max_columns})"
                continue
            yield reader.line_num, fields, None


def csv_with_header(source: Source) -> tuple[list[str], Iterator[tuple[int, list[str] | None, str | None]]]:
    """The header fields and an iterator over the remaining records of :func:`iter_csv_rows`."""
    rows = iter_csv_rows(source)
    try:
        _, header, err = next(rows)
    except StopIteration:
        raise InputFileError(source_name(source), "empty file") from None
    if header is None:
        raise InputFileError(source_name(source), f"unreadable header: {err}")
    return header, rows


def check_header_width(name: str, n_columns: int) -> None:
    """Refuse a header with more columns than :attr:`Limits.max_columns` (a file, not a row, problem)."""
    if n_columns > LIMITS.max_columns:
        raise InputFileError(name, f"header has {n_columns} columns (at most {LIMITS.max_columns}); not a data file")


def norm_name(name: str) -> str:
    """Column name normalised for recognition: lower case, no spaces/underscores/dashes."""
    return "".join(ch for ch in name.strip().lower() if ch not in " _-\ufeff")


def chunked(it, n: int = CHUNK_ROWS):
    """Group an iterator into lists of at most ``n`` items."""
    buf = []
    for x in it:
        buf.append(x)
        if len(buf) >= n:
            yield buf
            buf = []
    if buf:
        yield buf
