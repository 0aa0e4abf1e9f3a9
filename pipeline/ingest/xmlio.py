"""Reading XML inputs (SUMO edgeData, SUMO FCD) as bounded event streams.

Every byte comes through :func:`pipeline.ingest.textio.open_binary` (regular files only,
gzip sniffed, the per-file decompressed cap), and is parsed by :mod:`defusedxml`, which
refuses a DTD and any entity declaration before it is expanded: an entity bomb is one
error line, not gigabytes. Element nesting deeper than :data:`MAX_DEPTH` is refused too
(SUMO's formats are three levels deep), so a crafted file cannot build a deep tree.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections.abc import Iterator
from contextlib import contextmanager

from defusedxml import DefusedXmlException
from defusedxml.ElementTree import iterparse as _safe_iterparse

from pipeline.errors import InputFileError
from pipeline.ingest import textio
from pipeline.ingest.textio import Source, open_binary, source_name

#: Deepest element nesting accepted (edgeData and FCD are 3 deep; a margin for wrappers).
MAX_DEPTH = 32


@contextmanager
def xml_events(source: Source, what: str, lines: bool = True) -> Iterator[Iterator[tuple[str, ET.Element]]]:
    """``(event, element)`` pairs (``start``, ``end``, and ``overlong``) of an XML input, capped.

    Parameters
    ----------
    source : path or binary file object
    what : str
        The format, for error messages ("SUMO edgeData XML").
    lines : bool
        Also apply the line cap (:class:`~pipeline.ingest.textio.CappedStream`; SUMO writes
        one element a line). Without it the parser would hold a token of any length (an
        endless attribute value) in memory. A line over the cap reaches the parser as
        :data:`~pipeline.ingest.textio.OVERLONG` text between two tags, and is handed on as
        one ``("overlong", element before it)`` event, for the caller to quarantine; a line
        holding tags that the rest of the document needs ends in a parse error naming the cap.

    Raises
    ------
    InputFileError
        Not well-formed, a DTD or entity declaration, nesting deeper than :data:`MAX_DEPTH`,
        or the caps of :mod:`pipeline.ingest.textio` (one line naming the file and the cause).
    """
    name = source_name(source)
    marker = textio.OVERLONG.decode()
    with open_binary(source, lines=lines) as f:
        def events():
            depth = 0
            prev = None  # the event before: the text after its tag is complete once the next tag is seen

            def cut(event, el) -> int:  # markers in the text after this event's tag, taken out
                attr = "text" if event == "start" else "tail"
                text = getattr(el, attr)
                if not text or marker not in text:
                    return 0
                setattr(el, attr, text.replace(marker, ""))
                return text.count(marker)

            try:
                for event, el in _safe_iterparse(f, events=("start", "end"), forbid_dtd=True):
                    # The parser runs ahead of the events, so an element's tail may already be set when
                    # it is handed on (and the caller may clear it): look before and after handing it on.
                    for _ in range(cut(*prev) if prev else 0):
                        yield "overlong", prev[1]
                    prev = (event, el)
                    for _ in range(cut(event, el) if event == "end" else 0):
                        yield "overlong", el
                    if event == "start":
                        depth += 1
                        if depth > MAX_DEPTH:
                            raise InputFileError(name, f"XML nested deeper than {MAX_DEPTH} elements; not {what}")
                    else:
                        depth -= 1
                    yield event, el
            except DefusedXmlException as e:
                raise InputFileError(name, f"refused: {type(e).__name__} ({e}); {what} has no DTD or entities") from None
            except ET.ParseError as e:
                cut = getattr(f.raw, "overlong", 0)
                why = (f" (a line was over the {textio.LIMITS.max_line_bytes}-byte line cap and not read)"
                       if cut else "")
                raise InputFileError(name, f"not well-formed {what}: {e}{why}") from None

        yield events()
