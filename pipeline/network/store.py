"""Reading the network tables back: info, fingerprint, frames, graph, GeoParquet export."""

from __future__ import annotations

import hashlib
import io
import json
from pathlib import Path

import duckdb
import networkx as nx
import pandas as pd
import shapely

from pipeline.db import db_files, table_exists
from pipeline.errors import KerbError
from pipeline.safeio import write_atomic

#: Columns of ``segments`` that enter the fingerprint, in this order.
_FP_COLUMNS = ("segment_id", "osm_way_id", "from_node", "to_node", "part", "n_parts",
               "round(length_m, 3)", "highway", "name", "oneway", "reverse_segment_id", "geometry")


def db_file(con: duckdb.DuckDBPyConnection) -> Path:
    """Path of the database file behind ``con``."""
    row = con.execute(
        "SELECT path FROM duckdb_databases() WHERE database_name = current_database()"
    ).fetchone()
    if not row or not row[0]:
        raise KerbError("the network stage needs a file database (not :memory:)")
    return Path(row[0])


def meta(con: duckdb.DuckDBPyConnection) -> dict[str, str]:
    """``network_meta`` as a dict (empty when no network was built)."""
    return dict(con.execute("SELECT key, value FROM network_meta").fetchall())


def require_network(con: duckdb.DuckDBPyConnection) -> dict[str, str]:
    """``network_meta``, or a KerbError telling the user to build the network first."""
    m = meta(con)
    if not m or not con.execute("SELECT count(*) FROM segments").fetchone()[0]:
        raise KerbError("no road network in the database (run `kerb network build OSM_FILE` first)")
    return m


def network_fingerprint(con: duckdb.DuckDBPyConnection) -> str:
    """SHA-256 (hex) of the ``segments`` table's content, independent of row order.

    Rows are hashed in ``segment_id`` order, fields separated by ``0x1f``; the geometry enters
    as its WKB bytes and the length rounded to the millimetre. The build stores the same value
    in ``network_meta['fingerprint']``; exported vehicle files carry it.
    """
    h = hashlib.sha256()
    cur = con.execute(f"SELECT {', '.join(_FP_COLUMNS)} FROM segments ORDER BY segment_id")
    while True:
        rows = cur.fetchmany(10_000)
        if not rows:
            break
        for row in rows:
            for v in row:
                h.update(v if isinstance(v, (bytes, bytearray)) else repr(v).encode())
                h.update(b"\x1f")
            h.update(b"\n")
    return h.hexdigest()


def stored_fingerprint(con: duckdb.DuckDBPyConnection) -> str:
    """The fingerprint the build stored (``network_meta['fingerprint']``), else
    :func:`network_fingerprint` computed now (the SHA-256 of nothing when there are no segments)."""
    if table_exists(con, "network_meta"):
        row = con.execute("SELECT value FROM network_meta WHERE key = 'fingerprint'").fetchone()
        if row and row[0]:
            return str(row[0])
    if not table_exists(con, "segments"):
        return hashlib.sha256(b"").hexdigest()
    return network_fingerprint(con)


def metric_crs(con: duckdb.DuckDBPyConnection) -> str:
    """The metric CRS (``"EPSG:326zz"``, UTM) in which segment lengths were measured."""
    return require_network(con)["crs"]


def network_info(con: duckdb.DuckDBPyConnection) -> dict:
    """Summary of the built network.

    Returns
    -------
    dict
        ``segments, successors, total_km, max_segment_length_m, share_with_successor,
        bbox [min_lon, min_lat, max_lon, max_lat], sumo_edges_mapped, sumo_coverage`` (fraction
        of segment length mapped onto SUMO edges, None without a SUMO net), ``graph_total_km``,
        ``length_vs_graph_pct`` (segment total vs the graph's geodesic total),
        ``osmnx_graph_total_km`` (osmnx's spherical lengths), ``crs, fingerprint, source_path, source_sha256, max_segment_m,
        sumo_net, built_at``.
    """
    m = require_network(con)
    n, total, longest = con.execute("SELECT count(*), sum(length_m), max(length_m) FROM segments").fetchone()
    n_succ = con.execute("SELECT count(*) FROM segment_successors").fetchone()[0]
    with_succ = con.execute(
        "SELECT count(DISTINCT segment_id) FROM segment_successors"
    ).fetchone()[0]
    mapped = n_edges = None
    if m.get("sumo_net"):
        mapped = con.execute(
            "SELECT coalesce(sum(least(x.overlap_m, s.length_m)), 0) FROM segments s JOIN "
            "(SELECT segment_id, sum(overlap_m) AS overlap_m FROM segment_sumo GROUP BY segment_id) x USING (segment_id)"
        ).fetchone()[0]
        n_edges = con.execute("SELECT count(DISTINCT sumo_edge_id) FROM segment_sumo").fetchone()[0]
    graph_m = float(m.get("graph_length_m", "nan"))
    return {
        "segments": int(n),
        "successors": int(n_succ),
        "total_km": round(total / 1000.0, 3),
        "max_segment_length_m": round(float(longest), 3),
        "share_with_successor": round(with_succ / n, 5),
        "bbox": json.loads(m["bbox"]),
        "graph_total_km": round(graph_m / 1000.0, 3),
        "length_vs_graph_pct": round(100.0 * (total - graph_m) / graph_m, 4),
        "osmnx_graph_total_km": round(float(m.get("osmnx_length_m", "nan")) / 1000.0, 3),
        "sumo_edges_mapped": n_edges,
        "sumo_coverage": None if mapped is None else round(float(mapped) / total, 5),
        "crs": m["crs"],
        "fingerprint": m["fingerprint"],
        "source_path": m["source_path"],
        "source_sha256": m["source_sha256"],
        "max_segment_m": float(m["max_segment_m"]),
        "sumo_net": m.get("sumo_net") or None,
        "built_at": m["built_at"],
    }


def segments_frame(con: duckdb.DuckDBPyConnection):
    """All segments as a GeoDataFrame (WGS84, EPSG:4326), every column of ``segments``.

    Returns
    -------
    geopandas.GeoDataFrame
        Indexed 0..n-1 in ``segment_id`` order, geometry decoded from WKB.
    """
    # geopandas: start-up time; only the spatial joins need it
    import geopandas as gpd

    require_network(con)
    df = con.execute("SELECT * FROM segments ORDER BY segment_id").df()
    geom = shapely.from_wkb(df.pop("geometry").map(bytes).to_numpy())
    return gpd.GeoDataFrame(df, geometry=geom, crs="EPSG:4326")


def segment_graph(con: duckdb.DuckDBPyConnection) -> nx.DiGraph:
    """The segment graph: nodes are ``segment_id`` (attr ``length_m``), edges the successors."""
    require_network(con)
    g = nx.DiGraph()
    for sid, length in con.execute("SELECT segment_id, length_m FROM segments").fetchall():
        g.add_node(sid, length_m=length)
    g.add_edges_from(con.execute("SELECT segment_id, next_segment_id FROM segment_successors").fetchall())
    return g


def export_segments(con: duckdb.DuckDBPyConnection, out_path) -> dict:
    """Write the segments as GeoParquet (WGS84 geometry, ``segment_id`` column).

    Returns
    -------
    dict
        ``out, segments, bytes``.
    """
    out = Path(out_path)
    gdf = segments_frame(con)
    buf = io.BytesIO()
    gdf.to_parquet(buf, index=False)
    # like the schedule export: never over the database, a device/FIFO, a symlink or a non-Parquet file
    write_atomic(out, buf.getvalue(), protect=db_files(con), owned_magic=b"PAR1")
    return {"out": str(out), "segments": int(len(gdf)), "bytes": out.stat().st_size}


def write_network(con, seg: pd.DataFrame, succ: pd.DataFrame, mapping: pd.DataFrame | None, meta_rows: dict) -> str:
    """Replace the network tables with new content (call inside ``stage_run``).

    Returns the fingerprint of the written ``segments`` table (also stored in meta).
    """
    for t in ("segment_sumo", "segment_successors", "segments", "network_meta"):
        con.execute(f"DELETE FROM {t}")
    cols = ["segment_id", "osm_way_id", "from_node", "to_node", "part", "n_parts", "length_m", "highway", "name",
            "oneway", "reverse_segment_id", "geometry", "osm_way_ids", "edge_offset_m", "edge_length_m"]
    seg_in = seg[cols]  # noqa: F841 (DuckDB scans the local frame by name)
    con.execute(f"INSERT INTO segments ({', '.join(cols)}) SELECT {', '.join(cols)} FROM seg_in")
    succ_in = succ[["segment_id", "next_segment_id"]]  # noqa: F841
    con.execute("INSERT INTO segment_successors SELECT segment_id, next_segment_id FROM succ_in")
    if mapping is not None and len(mapping):
        mcols = ["segment_id", "sumo_edge_id", "overlap_m", "seg_start_m", "seg_end_m", "edge_start_m",
                 "edge_end_m", "mean_dist_m", "way_match"]
        map_in = mapping[mcols]  # noqa: F841
        con.execute(f"INSERT INTO segment_sumo ({', '.join(mcols)}) SELECT {', '.join(mcols)} FROM map_in")
    fp = network_fingerprint(con)
    rows = dict(meta_rows, fingerprint=fp)
    con.executemany("INSERT INTO network_meta VALUES (?, ?)", [[k, str(v)] for k, v in rows.items()])
    return fp
