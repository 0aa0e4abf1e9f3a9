"""Reading input files as streams: gzip sniffing and chunked, row-numbered CSV.

Readers take a path or an open binary file object (``io.BytesIO`` works), so they can be
fuzzed in memory. CSV is read with the standard ``csv`` module rather than a bulk parser
because every row must keep its line number and a malformed row must come out as a
quarantine row, not be skipped or abort the file.
"""

from __future__ import annotations

import csv
import gzip
import io
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from pipeline.errors import InputFileError

Source = str | os.PathLike | io.IOBase

#: Rows per chunk: bounds memory whatever the file size.
CHUNK_ROWS = 100_000


def source_name(source: Source) -> str:
    """A printable name for error messages."""
    if isinstance(source, (str, os.PathLike)):
        return str(source)
    return getattr(source, "name", "<memory>")


@contextmanager
def open_binary(source: Source) -> Iterator[io.BufferedIOBase]:
    """Open a path or pass through a binary file object, gunzipping when it starts with the gzip magic."""
    own = isinstance(source, (str, os.PathLike))
    try:
        f = open(source, "rb") if own else source
    except FileNotFoundError:
        raise InputFileError(source, "file not found") from None
    except OSError as e:
        raise InputFileError(source, f"cannot open: {e.strerror or e}") from None
    try:
        head = f.peek(2)[:2] if hasattr(f, "peek") else _peek(f, 2)
        yield gzip.GzipFile(fileobj=f) if head == b"\x1f\x8b" else f
    finally:
        if own:
            f.close()


def _peek(f, n: int) -> bytes:
    pos = f.tell()
    b = f.read(n)
    f.seek(pos)
    return b


def head_bytes(source: Source, n: int = 4096) -> bytes:
    """First ``n`` (decompressed) bytes of a source, leaving a file object where it was."""
    pos = None if isinstance(source, (str, os.PathLike)) else source.tell()
    try:
        with open_binary(source) as f:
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
