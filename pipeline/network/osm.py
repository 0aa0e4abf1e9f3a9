"""Reading OpenStreetMap files: validation, conversion to OSM XML, the drivable-way filter.

osmnx reads OSM XML only and netconvert reads OSM XML only, while users hand us ``.osm``,
``.osm.gz``, ``.osm.bz2`` or ``.osm.pbf``. pyosmium (libosmium) reads all four, so every input
goes through :func:`convert_osm` once: it writes a full OSM XML copy (for netconvert, which
needs footways, signals and sidewalk tags) and a drivable-only copy (for osmnx, which would
otherwise turn every footway and railway into graph edges: ``graph_from_xml`` has no filter).

The drivable filter is osmnx's own ``network_type="drive"`` Overpass filter, re-implemented on
tags with the same regex semantics (``!~`` means "absent or no regex match").
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path

from pipeline.errors import InputFileError, KerbError
from pipeline.safeio import file_sha256

#: Suffixes we accept (libosmium picks the format from them).
SUFFIXES = (".osm", ".osm.gz", ".osm.bz2", ".osm.pbf", ".pbf")

#: osmnx 2.1 ``drive`` filter: tag -> regex that must NOT match (tag absent is fine).
_DRIVE_EXCLUDE = {
    "area": re.compile("yes"),
    "access": re.compile("private"),
    "highway": re.compile(
        "abandoned|bridleway|bus_guideway|construction|corridor|cycleway|elevator|escalator|"
        "footway|no|path|pedestrian|planned|platform|proposed|raceway|razed|rest_area|service|"
        "services|steps|track"
    ),
    "motor_vehicle": re.compile("no"),
    "motorcar": re.compile("no"),
    "service": re.compile("alley|driveway|emergency_access|parking|parking_aisle|private"),
}

#: Way tags the array graph reads: the drive filter's, osmnx's one-way rules, the segment name.
_TAG_KEYS = (*_DRIVE_EXCLUDE, "oneway", "junction", "name")


def is_drivable(tags: dict[str, str]) -> bool:
    """True when a way's tags pass osmnx's ``drive`` network filter.

    Parameters
    ----------
    tags : dict
        The OSM way's tags.
    """
    if "highway" not in tags:
        return False
    for key, rx in _DRIVE_EXCLUDE.items():
        v = tags.get(key)
        if v is not None and rx.search(v):
            return False
    return True


@dataclass
class OsmExtract:
    """What :func:`convert_osm` produced.

    Attributes
    ----------
    full_xml : Path
        Every node/way/relation of the input as OSM XML (netconvert's input).
    drive_xml : Path or None
        Drivable ways and the nodes they use, as OSM XML (osmnx's input); only when asked for.
    n_nodes, n_ways, n_drivable_ways, n_clipped_ways : int
        Counts read from the input (clipped: drivable ways cut to the nodes inside the file).
    sha256 : str
        SHA-256 of the input file's bytes.
    way_tags : dict
        Drivable way id -> tags (all of them with ``drive_xml``, else those in ``_TAG_KEYS``).
    drive_ways : list of (int, list of int)
        Drivable ways in file order: way id and node refs (cut to nodes present in the file).
    node_lonlat : dict
        Node id -> (lon, lat) of (at least) every node the drivable ways use.
    """

    full_xml: Path
    drive_xml: Path | None
    n_nodes: int
    n_ways: int
    n_drivable_ways: int
    n_clipped_ways: int
    sha256: str
    way_tags: dict[int, dict[str, str]]
    drive_ways: list[tuple[int, list[int]]] = field(default_factory=list)
    node_lonlat: dict[int, tuple[float, float]] = field(default_factory=dict)


def check_osm_path(path: Path) -> None:
    """Reject a path that cannot be an OSM file before any parsing.

    Raises
    ------
    InputFileError
        Missing, not a file, empty, or an unsupported suffix.
    """
    if not path.exists():
        raise InputFileError(path, "no such file")
    if not path.is_file():
        raise InputFileError(path, "not a file")
    if path.stat().st_size == 0:
        raise InputFileError(path, "file is empty")
    name = path.name.lower()
    if not name.endswith(SUFFIXES):
        raise InputFileError(path, f"unsupported file type (expected one of {', '.join(SUFFIXES)})")


#: Shortest allowed segment split length (metres).
MIN_SEGMENT_M = 5.0


def check_build_args(osm_path, max_segment_m) -> tuple[Path, float]:
    """Cheap checks of ``kerb network build`` arguments, before anything is parsed.

    Returns
    -------
    (Path, float)
        The OSM path and ``max_segment_m`` as a float.

    Raises
    ------
    KerbError
        ``max_segment_m`` not a positive finite number; the path fails :func:`check_osm_path`.
    """
    try:
        max_m = float(max_segment_m)
    except (TypeError, ValueError):
        raise KerbError(f"--max-segment-m: not a number: {max_segment_m!r}") from None
    if not math.isfinite(max_m) or max_m < MIN_SEGMENT_M:
        # Shorter parts than a car's length only multiply rows (1e-300 would make ~1e300 of them).
        raise KerbError(f"--max-segment-m: must be a length of at least {MIN_SEGMENT_M:g} m, got {max_segment_m}")
    path = Path(osm_path)
    check_osm_path(path)
    return path, max_m


def convert_osm(path: Path, workdir: Path, drive_xml: bool = False) -> OsmExtract:
    """Read any supported OSM file: the full OSM XML copy, the drivable ways and their nodes.

    Parameters
    ----------
    path : Path
        ``.osm``, ``.osm.gz``, ``.osm.bz2`` or ``.osm.pbf``.
    workdir : Path
        Scratch folder for the XML files.
    drive_xml : bool
        Also write the drivable ways and their nodes as OSM XML (osmnx's input).

    Returns
    -------
    OsmExtract

    Raises
    ------
    InputFileError
        When libosmium cannot read the file (truncated PBF, text that is not OSM XML, ...) or
        the file holds no drivable road.
    """
    # osmium: only the OSM readers need it
    import osmium
    from osmium.osm import mutable

    check_osm_path(path)
    full_xml = workdir / "full.osm"
    drive_ways: list[tuple[int, list[int], dict[str, str]]] = []
    present: dict[int, tuple[float, float]] = {}
    try:
        # The copy runs inside libosmium (no Python object per OSM object); counting its lines
        # is how many nodes and ways the input holds (one element per line in libosmium's XML).
        with osmium.SimpleWriter(str(full_xml), overwrite=True) as writer:
            osmium.apply(str(path), writer)
        n_nodes, n_ways = _count_elements(full_xml)
        # Only ways tagged highway reach Python, with their nodes' locations looked up in C++.
        ways = (osmium.FileProcessor(str(path), osmium.osm.NODE | osmium.osm.WAY).with_locations()
                .with_filter(osmium.filter.EntityFilter(osmium.osm.WAY))
                .with_filter(osmium.filter.KeyFilter("highway")))
        for obj in ways:
            tg = obj.tags
            # osmnx's XML path keeps every tag; the array path needs only the ones it reads.
            tags = ({t.k: t.v for t in tg} if drive_xml
                    else {k: v for k in _TAG_KEYS if (v := tg.get(k)) is not None})
            if not is_drivable(tags):
                continue
            refs, complete = [], True
            for n in obj.nodes:
                refs.append(n.ref)
                loc = n.location
                if loc.valid():
                    present[n.ref] = (loc.lon, loc.lat)
                else:
                    complete = False
            drive_ways.append((obj.id, refs, tags, complete))
    except RuntimeError as e:
        first = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise InputFileError(path, f"not a readable OSM file ({first})") from None
    if n_nodes == 0 and n_ways == 0:
        raise InputFileError(path, "no OSM nodes or ways in the file")
    if not drive_ways:
        raise InputFileError(path, f"no drivable road in the extract ({n_ways} ways, none a drivable highway)")

    drive_ways, n_clipped = _clip_to_present_nodes(drive_ways, present)
    if not drive_ways:
        raise InputFileError(path, "no drivable road in the extract (every drivable way lacks its nodes)")
    drive_path = None
    if drive_xml:
        needed = {ref for _, refs, _ in drive_ways for ref in refs}
        drive_path = workdir / "drive.osm"
        with osmium.SimpleWriter(str(drive_path), overwrite=True) as writer:
            nodes = osmium.FileProcessor(str(path), osmium.osm.NODE).with_filter(osmium.filter.IdFilter(needed))
            for node in nodes:
                writer.add(node)
            for wid, refs, tags in drive_ways:
                writer.add_way(mutable.Way(id=wid, nodes=refs, tags=tags))
    return OsmExtract(full_xml, drive_path, n_nodes, n_ways, len(drive_ways), n_clipped, file_sha256(path),
                      {wid: tags for wid, _, tags in drive_ways}, [(wid, refs) for wid, refs, _ in drive_ways],
                      present)


def _count_elements(xml: Path, chunk: int = 1 << 24) -> tuple[int, int]:
    """Nodes and ways in a libosmium-written OSM XML file (each element starts its own line)."""
    pats = (b"\n  <node ", b"\n  <way ")
    counts = [0, 0]
    keep = max(len(p) for p in pats) - 1
    tail = b""
    with open(xml, "rb") as f:
        while block := f.read(chunk):
            buf = tail + block
            for k, p in enumerate(pats):
                # A match lying wholly inside the carried tail was counted with the last block.
                counts[k] += buf.count(p) - tail.count(p)
            tail = buf[-keep:]
    return counts[0], counts[1]


def _clip_to_present_nodes(ways, present):
    """Cut each way to its longest run of nodes present in the file.

    Extracts clipped at a bounding box keep ways whose far ends reference nodes outside the
    box; osmnx refuses such ways, and joining across the gap would invent a straight road.
    The longest run of consecutive present nodes is the part inside the extract.
    """
    out, n_clipped = [], 0
    for wid, refs, tags, complete in ways:
        if complete:
            out.append((wid, refs, tags))
            continue
        n_clipped += 1
        best: list[int] = []
        run: list[int] = []
        for r in refs + [None]:
            if r is not None and r in present:
                run.append(r)
            else:
                if len(run) > len(best):
                    best = run
                run = []
        if len(best) >= 2:
            out.append((wid, best, tags))
    return out, n_clipped


def copy_osm(src, dst, keep=None) -> Path:
    """Write ``src`` to ``dst`` (format from ``dst``'s suffix), keeping objects ``keep(obj)`` accepts.

    Used to make edited copies of real extracts (one way deleted, roads removed) and to convert
    between formats.
    """
    # osmium: only the OSM readers need it
    import osmium

    with osmium.SimpleWriter(str(dst), overwrite=True) as w:
        for obj in osmium.FileProcessor(str(src)):
            if keep is None or keep(obj):
                w.add(obj)
    return Path(dst)
