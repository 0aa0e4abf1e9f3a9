"""Running the network stage: prepare (no database), then write in one transaction."""

from __future__ import annotations

import gc
import json
import os
import shutil
import tempfile
import time
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import datetime, timezone
from pathlib import Path

import duckdb
import shapely

from pipeline.constructs.segment import PreparedNetwork
from pipeline.db import artefact_dir, stage_run
from pipeline.errors import InputFileError
from pipeline.network.osm import check_build_args, convert_osm
from pipeline.network.edges import edges_from_graph
from pipeline.network.fastgraph import drive_edges
from pipeline.network.segments import segment_edges
from pipeline.network.store import db_file, network_info, write_network
from pipeline.network.sumo_build import build_sumo_net, map_segments_to_sumo
from pipeline.progress import step


#: File name of the SUMO net inside the artefact folder.
SUMO_NET_NAME = "net.net.xml"


def _osmnx_graph(drive_xml: Path, source: Path):
    """The drivable directed graph (oneways respected, twins for two-way roads, simplified)."""
    # osmnx: ~1 s to import; only the network build needs it
    import osmnx as ox

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            G = ox.graph_from_xml(drive_xml, bidirectional=False, simplify=True, retain_all=False)
    except (ValueError, KeyError) as e:
        raise InputFileError(source, f"no usable drivable network ({str(e).splitlines()[0]})") from None
    if G.number_of_edges() == 0:
        raise InputFileError(source, "no drivable road in the extract (the graph has no edges)")
    return G


def drive_graph(ex, source: Path, graph: str = "arrays"):
    """The simplified drivable graph of a converted extract as an :class:`EdgeTable`.

    ``graph="arrays"`` builds it with :func:`pipeline.network.fastgraph.drive_edges`;
    ``graph="osmnx"`` with ``osmnx.graph_from_xml`` on ``ex.drive_xml`` (the reference the first
    is tested against; needs ``convert_osm(..., drive_xml=True)``).
    """
    if graph == "osmnx":
        return edges_from_graph(_osmnx_graph(ex.drive_xml, source))
    if graph != "arrays":
        raise ValueError(f"graph: 'arrays' or 'osmnx', got {graph!r}")
    E = drive_edges(ex.drive_ways, ex.way_tags, ex.node_lonlat)
    if len(E) == 0:
        raise InputFileError(source, "no drivable road in the extract (the graph has no edges)")
    return E


@contextmanager
def without_cyclic_gc() -> Iterator[None]:
    """Run the block with Python's cyclic garbage collector off (restored after, also on error).

    Reading a map makes a few Python objects per way and node (a 307k-way map: ~2 M lists, dicts
    and tuples that all stay alive), and every 700 new objects the collector scans the young ones,
    every few thousand the whole growing heap: on that map a third of the build (10.0 s with it,
    7.0 s without). The objects hold no reference cycles, so reference counting frees them all.
    """
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


def prepare_network(osm_path, max_segment_m: float = 100.0, build_sumo: bool = True,
                    graph: str = "arrays") -> PreparedNetwork:
    """Compute a network from an OSM file without touching any database.

    Parameters
    ----------
    osm_path : path
        ``.osm``, ``.osm.gz``, ``.osm.bz2`` or ``.osm.pbf``.
    max_segment_m : float
        Largest segment length; each junction-to-junction edge is cut into
        ``ceil(length / max_segment_m)`` equal parts.
    build_sumo : bool
        Also build the SUMO net (netconvert) and the segment <-> SUMO edge mapping.
    graph : {"arrays", "osmnx"}
        Who builds the simplified graph (:func:`drive_graph`); both give the same tables.

    Returns
    -------
    PreparedNetwork
        Call its ``cleanup()`` when done (``build_network`` does).

    Raises
    ------
    KerbError
        Bad ``max_segment_m``; unreadable, empty or truncated file; no drivable road; netconvert failure.
    """
    src, max_m = check_build_args(osm_path, max_segment_m)
    scratch = tempfile.TemporaryDirectory(prefix="kerb-network-")
    tmpd = Path(scratch.name)
    try:
        with without_cyclic_gc():
            step(f"reading {src}")
            ex = convert_osm(src, tmpd, drive_xml=graph == "osmnx")
            step(f"drivable graph from {ex.n_drivable_ways:,} drivable ways ({graph})")
            E = drive_graph(ex, src, graph)
            step(f"cutting {len(E):,} edges into segments of at most {max_m:g} m")
            seg, succ, crs, graph_len, osmnx_len = segment_edges(E, max_m, ex.way_tags)
        mapping = net_tmp = None
        if build_sumo:
            # sumolib: start-up time; only the SUMO steps read nets with it
            import sumolib

            step("building the SUMO net (netconvert)")
            net_tmp = build_sumo_net(ex.full_xml, tmpd / SUMO_NET_NAME)
            net = sumolib.net.readNet(str(net_tmp), withInternal=False)
            mapping = map_segments_to_sumo(seg, net)
    except BaseException:
        scratch.cleanup()
        raise
    bounds = shapely.bounds(shapely.from_wkb(seg["geometry"].to_numpy()))
    bbox = [float(bounds[:, 0].min()), float(bounds[:, 1].min()), float(bounds[:, 2].max()), float(bounds[:, 3].max())]
    meta = {
        "source_path": str(src.resolve()),
        "source_sha256": ex.sha256,
        "max_segment_m": max_m,
        "crs": crs,
        "built_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "graph_length_m": repr(graph_len),
        "osmnx_length_m": repr(osmnx_len),
        "bbox": json.dumps(bbox),
        "osm_nodes": ex.n_nodes,
        "osm_ways": ex.n_ways,
        "drivable_ways": ex.n_drivable_ways,
        "clipped_ways": ex.n_clipped_ways,
    }
    params = {"osm_path": str(src), "max_segment_m": max_m, "build_sumo": build_sumo}
    if graph != "arrays":
        params["graph"] = graph
    return PreparedNetwork(seg, succ, mapping, meta, net_tmp, params, scratch)


def write_prepared(con: duckdb.DuckDBPyConnection, prep: PreparedNetwork, sumo_dir=None) -> str:
    """Replace the network tables with ``prep`` in one ``stage_run(con, "network", ...)``.

    The SUMO net is moved to ``sumo_dir/net.net.xml`` (default: the database's artefact folder)
    as the last step inside the transaction. Returns the fingerprint.
    """
    net_final = (Path(sumo_dir) if sumo_dir else artefact_dir(db_file(con))) / SUMO_NET_NAME
    meta = dict(prep.meta, sumo_net=str(net_final.resolve()) if prep.sumo_net_tmp is not None else "")
    with stage_run(con, "network", prep.params) as rec:
        fp = write_network(con, prep.segments, prep.successors, prep.mapping, meta)
        rec.rows_in = int(prep.meta["osm_ways"])
        rec.rows_out = len(prep.segments)
        rec.message = f"{len(prep.segments)} segments, fingerprint {fp[:12]}"
        if prep.sumo_net_tmp is not None:
            # Last step inside the transaction: a failed move rolls the tables back too.
            net_final.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(prep.sumo_net_tmp, str(net_final) + ".tmp")
            os.replace(str(net_final) + ".tmp", net_final)
    return fp


def build_network(con: duckdb.DuckDBPyConnection, osm_path, max_segment_m: float = 100.0,
                  sumo_dir=None, build_sumo: bool = True) -> dict:
    """Build the road network of an OSM file into the database.

    Everything is computed and validated first (:func:`prepare_network`); the tables
    ``segments``, ``segment_successors``, ``segment_sumo`` and ``network_meta`` are then
    replaced in one ``stage_run(con, "network", ...)`` transaction (:func:`write_prepared`), so
    bad input leaves the database unchanged.

    Parameters
    ----------
    con : duckdb.DuckDBPyConnection
        Read-write connection to a file database.
    osm_path : path
        ``.osm``, ``.osm.gz``, ``.osm.bz2`` or ``.osm.pbf``.
    max_segment_m : float
        Largest segment length in metres (> 0).
    sumo_dir : path, optional
        Folder for ``net.net.xml``; default :func:`pipeline.db.artefact_dir` of the database.
    build_sumo : bool
        Build the SUMO net and the mapping (netconvert, ~10 s for a city centre).

    Returns
    -------
    dict
        :func:`network_info` of the new network plus ``wall_s``.

    Raises
    ------
    KerbError
        See :func:`prepare_network`.
    """
    t0 = time.perf_counter()
    prep = prepare_network(osm_path, max_segment_m, build_sumo)
    try:
        write_prepared(con, prep, sumo_dir)
    finally:
        prep.cleanup()
    info = network_info(con)
    info["wall_s"] = round(time.perf_counter() - t0, 2)
    return info
