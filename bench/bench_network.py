"""Network stage benchmark: build time per phase, the issue-#2 figures, id stability, mapping quality.

Runs on ``../shared/data/dublin/dublin.osm.pbf`` when present, else on pyrosm's Helsinki extract.
Peers, side by side: osmnx alone (``graph_from_xml`` on the same drivable XML), pyrosm's own
``driving`` network of the same file, and netconvert alone (the part of our build it takes).
Then the large-map comparison of :mod:`bench.network_scale` (Dublin and the largest Kubicka
network, the code before and after the array graph). Results also go to ``bench/out/bench_network.json``.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench.child_rss import mb, run_measured

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
DUBLIN = REPO.parent / "shared" / "data" / "dublin" / "dublin.osm.pbf"


def _timed(fn, *a, **kw):
    t0 = time.perf_counter()
    out = fn(*a, **kw)
    return out, time.perf_counter() - t0


def _phases(pbf: Path, work: Path) -> dict:
    """Time each phase of the build separately (same functions build_network calls)."""
    import sumolib

    from pipeline.network.stage import drive_graph
    from pipeline.network.osm import convert_osm
    from pipeline.network.segments import segment_edges
    from pipeline.network.sumo_build import build_sumo_net, map_segments_to_sumo

    ex, t_read = _timed(convert_osm, pbf, work, drive_xml=True)
    E, t_graph = _timed(drive_graph, ex, pbf)
    (seg, succ, *_), t_seg = _timed(segment_edges, E, 100.0, ex.way_tags)
    net_path, t_netconvert = _timed(build_sumo_net, ex.full_xml, work / "net.net.xml")
    net, t_readnet = _timed(sumolib.net.readNet, str(net_path), withInternal=False)
    _, t_map = _timed(map_segments_to_sumo, seg, net)
    return {
        "read_osm_s": round(t_read, 2), "array_graph_s": round(t_graph, 2), "segments_s": round(t_seg, 2),
        "netconvert_s": round(t_netconvert, 2), "read_net_s": round(t_readnet, 2), "mapping_s": round(t_map, 2),
        "drive_xml": ex.drive_xml,
    }


def _peers(pbf: Path, drive_xml: Path) -> dict:
    import osmnx as ox

    G, t_osmnx = _timed(ox.graph_from_xml, drive_xml, simplify=True, retain_all=False)
    out = {"osmnx_graph_from_xml_s": round(t_osmnx, 2), "osmnx_edges": G.number_of_edges(),
           "osmnx_km": round(sum(d["length"] for *_, d in G.edges(data=True)) / 1000, 3)}
    try:
        import pyrosm

        def drive():
            return pyrosm.OSM(str(pbf)).get_network(network_type="driving")

        edges, t_pyrosm = _timed(drive)
        out.update(pyrosm_driving_s=round(t_pyrosm, 2), pyrosm_edges=int(len(edges)),
                   pyrosm_km=round(float(edges["length"].sum()) / 1000, 3))
    except Exception as e:  # a peer that fails must not hide our figures
        out["pyrosm_error"] = f"{type(e).__name__}: {e}"
    return out


def _id_stability(pbf: Path, work: Path, seg) -> dict:
    import numpy as np
    import shapely

    from pipeline.network.stage import prepare_network
    from pipeline.network.osm import copy_osm
    from pipeline.network.segments import independent_ways

    def ids(path):
        prep = prepare_network(path, 100.0, build_sumo=False)
        try:
            return set(prep.segments["segment_id"])
        finally:
            prep.cleanup()

    base = set(seg["segment_id"])
    again = ids(pbf)
    mid = shapely.centroid(shapely.from_wkb(seg["geometry"].map(bytes).to_numpy()))
    seg = seg.assign(d=np.hypot(shapely.get_x(mid) - shapely.get_x(mid).mean(), shapely.get_y(mid) - shapely.get_y(mid).mean()))
    cands = independent_ways(seg)
    far = int(seg[seg["osm_way_id"].isin(cands)].groupby("osm_way_id")["d"].mean().idxmax())
    out = {"rebuild_identical": again == base, "independent_ways": len(cands), "deleted_way": far}
    edited = ids(copy_osm(pbf, work / "edited.osm.pbf", keep=lambda o: not (o.is_way() and o.id == far)))
    own = set(seg.loc[seg["osm_way_id"] == far, "segment_id"])
    out.update(deleted_way_segments=len(own), ids_gone=len(base - edited), ids_new=len(edited - base),
               only_that_way_changed=(base - edited == own and not edited - base))
    # an arbitrary way (a side street ending on a through road): how far do id changes reach?
    side = int(seg[~seg["osm_way_id"].isin(cands) & (seg["osm_way_ids"].map(len) == 1)]
               .groupby("osm_way_id")["d"].mean().idxmax())
    edited = ids(copy_osm(pbf, work / "edited2.osm.pbf", keep=lambda o: not (o.is_way() and o.id == side)))
    own = set(seg.loc[seg["osm_way_id"] == side, "segment_id"])
    out.update(any_way=side, any_way_segments=len(own), any_way_other_ids_changed=len((base - edited) - own))
    return out


def main() -> dict:
    from pipeline.db import connect
    from pipeline.network import network_info
    from pipeline.network.check import position_roundtrip, route_connectivity

    pbf = DUBLIN if DUBLIN.exists() else Path(__import__("pyrosm").get_data("helsinki_pbf"))
    print(f"input: {pbf}")
    with tempfile.TemporaryDirectory(prefix="kerb-bench-network-") as tmp:
        work = Path(tmp)
        db = work / "bench.duckdb"
        # 1. the real command, end to end, in its own process (wall time and peak memory)
        t0 = time.perf_counter()
        cp, rss_mb = run_measured([sys.executable, "-m", "cli.main", "--db", str(db), "network", "build", str(pbf)],
                                  cwd=REPO, capture_output=True, text=True,
                                  env={**__import__("os").environ, "KERB_PROGRESS": "0"})
        wall = time.perf_counter() - t0
        if cp.returncode != 0:
            raise RuntimeError(cp.stderr.strip())
        con = connect(db, read_only=True)
        info = network_info(con)
        seg = con.execute("SELECT segment_id, osm_way_id, osm_way_ids, from_node, to_node, geometry FROM segments").df()
        quality = {"positions": position_roundtrip(con, samples=500), "routes": route_connectivity(con, walks=100)}
        mapped_by_way = con.execute("SELECT avg(way_match::INT) FROM segment_sumo").fetchone()[0]
        # pyrosm's network lists each two-way road once: compare with our km counting twins once
        undirected_km = con.execute(
            "SELECT sum(length_m) / 1000 FROM segments WHERE reverse_segment_id IS NULL OR segment_id < reverse_segment_id"
        ).fetchone()[0]
        con.close()
        phases = _phases(pbf, work)
        peers = _peers(pbf, phases.pop("drive_xml"))
        stability = _id_stability(pbf, work, seg)
    result = {
        "input": str(pbf),
        "wall_s_cli": round(wall, 2), "peak_rss_mb": rss_mb and round(rss_mb, 1),
        "segments": info["segments"], "total_km": info["total_km"], "undirected_km": round(undirected_km, 3),
        "max_segment_length_m": info["max_segment_length_m"],
        "length_vs_graph_pct": info["length_vs_graph_pct"], "osmnx_graph_total_km": info["osmnx_graph_total_km"],
        "share_with_successor": info["share_with_successor"],
        "sumo_coverage": info["sumo_coverage"], "sumo_rows_via_way_id": round(float(mapped_by_way), 4),
        "phases": phases, "peers": peers, "id_stability": stability, "mapping_quality": quality,
    }
    sec = sum(phases.values())
    print(f"segments {result['segments']:,}, {result['total_km']} km drivable directed (osmnx {peers['osmnx_km']} km, "
          f"spherical); {result['undirected_km']} km as roads (pyrosm driving: {peers.get('pyrosm_km')} km)")
    print(f"max segment {result['max_segment_length_m']} m; segment total vs graph {result['length_vs_graph_pct']:+.4f} %; "
          f"with successor {100 * result['share_with_successor']:.2f} %; SUMO coverage {100 * result['sumo_coverage']:.2f} %")
    print(f"wall {wall:.1f} s CLI (peak RSS {mb(rss_mb)}); phases {json.dumps(phases)} (sum {sec:.1f} s)")
    print(f"netconvert is {100 * phases['netconvert_s'] / sec:.0f} % of the build; osmnx graph_from_xml "
          f"{peers['osmnx_graph_from_xml_s']} s; pyrosm driving network {peers.get('pyrosm_driving_s')} s")
    print(f"id stability: {json.dumps(stability)}")
    print(f"mapping quality: {json.dumps(quality)}")
    from bench import network_scale

    result["scale"] = network_scale.main()
    (HERE / "out").mkdir(exist_ok=True)
    (HERE / "out" / "bench_network.json").write_text(json.dumps(result, indent=2, default=str))
    return result


if __name__ == "__main__":
    main()
