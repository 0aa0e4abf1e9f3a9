"""CLI commands of the network stage (thin layer over pipeline.network)."""

from __future__ import annotations

from pathlib import Path

import typer

from cli.apps import app, network_app  # noqa: F401
from cli.common import db_path, emit


def _show_info(info: dict) -> None:
    cov = info.get("sumo_coverage")
    lines = [
        ("segments", f"{info['segments']:,}  ({info['successors']:,} successor pairs, "
                     f"{100 * info['share_with_successor']:.2f} % have a successor)"),
        ("drivable length", f"{info['total_km']:.3f} km  (graph {info['graph_total_km']:.3f} km, "
                            f"{info['length_vs_graph_pct']:+.4f} %)"),
        ("longest segment", f"{info['max_segment_length_m']:.3f} m  (limit {info['max_segment_m']:g} m)"),
        ("bounding box", "lon {:.5f}..{:.5f}, lat {:.5f}..{:.5f}".format(
            info["bbox"][0], info["bbox"][2], info["bbox"][1], info["bbox"][3])),
        ("SUMO net", info.get("sumo_net") or "(not built)"),
        ("SUMO coverage", "-" if cov is None else f"{100 * cov:.2f} % of segment length on "
                                                   f"{info['sumo_edges_mapped']:,} SUMO edges"),
        ("metric CRS", info["crs"]),
        ("source", f"{info['source_path']} (sha256 {info['source_sha256'][:12]})"),
        ("fingerprint", info["fingerprint"]),
        ("built at", info["built_at"]),
    ]
    if "wall_s" in info:
        lines.append(("wall time", f"{info['wall_s']:.1f} s"))
    width = max(len(k) for k, _ in lines)
    for k, v in lines:
        print(f"{k.ljust(width)}  {v}")


@network_app.command("build")
def build(
    osm_file: Path = typer.Argument(..., help="OpenStreetMap file: .osm, .osm.gz, .osm.bz2 or .osm.pbf"),
    max_segment_m: float = typer.Option(100.0, "--max-segment-m", help="Largest segment length in metres."),
    no_sumo: bool = typer.Option(False, "--no-sumo", help="Skip the SUMO net and the mapping."),
) -> None:
    """Build segments, successors, the SUMO net and the segment <-> SUMO mapping from OSM."""
    import time

    from pipeline.network.osm import check_build_args

    t0 = time.perf_counter()
    check_build_args(osm_file, max_segment_m)  # fail fast, before the heavy imports

    from pipeline.db import connect
    from pipeline.network import network_info, prepare_network, write_prepared

    # Compute everything before opening the database: bad input never touches it, and the
    # write lock is held only for the short final transaction.
    prep = prepare_network(osm_file, max_segment_m, build_sumo=not no_sumo)
    try:
        con = connect(db_path())
        try:
            write_prepared(con, prep)
            info = network_info(con)
        finally:
            con.close()
    finally:
        prep.cleanup()
    info["wall_s"] = round(time.perf_counter() - t0, 2)
    emit(info, _show_info)


@network_app.command("info")
def info() -> None:
    """Counts, total length, bounding box, SUMO mapping coverage of the built network."""
    from pipeline.db import connect
    from pipeline.network import network_info

    con = connect(db_path(), read_only=True)
    try:
        emit(network_info(con), _show_info)
    finally:
        con.close()


@network_app.command("export")
def export(out: Path = typer.Option(..., "--out", help="GeoParquet file to write.")) -> None:
    """Write the segments as GeoParquet (WGS84 geometry, segment_id column)."""
    from pipeline.db import connect
    from pipeline.network import export_segments

    con = connect(db_path(), read_only=True)
    try:
        emit(export_segments(con, out))
    finally:
        con.close()
