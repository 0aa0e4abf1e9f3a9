"""Network stage on the real Helsinki extract: tables, lengths, ids, successors, SUMO mapping, CLI."""

from __future__ import annotations

import json
import random

import duckdb
import numpy as np
import pytest
import shapely


@pytest.fixture(scope="module")
def con(helsinki_network):
    c = duckdb.connect(str(helsinki_network), read_only=True)
    yield c
    c.close()


def test_segments_are_cut_equally_and_keep_the_graph_length(con):
    from pipeline.network import network_info, segments_frame

    info = network_info(con)
    assert info["segments"] > 300
    assert info["max_segment_length_m"] <= 100.0 + 1e-3
    assert abs(info["length_vs_graph_pct"]) < 0.1
    seg = segments_frame(con)
    assert seg.crs.to_epsg() == 4326 and seg["segment_id"].is_unique
    # lengths are measured in the stored metric CRS and pieces of one edge are equal
    utm = seg.to_crs(info["crs"])
    assert np.allclose(utm.geometry.length, seg["length_m"], rtol=1e-6)
    per_edge = seg.groupby(["osm_way_id", "from_node", "to_node", "edge_length_m"])["length_m"]
    assert (per_edge.max() - per_edge.min()).max() < 1e-3
    assert ((seg["edge_length_m"] / seg["n_parts"] - seg["length_m"]).abs() < 1e-3).all()
    assert seg["highway"].notna().all()
    # cutting pieces touch end to end: piece p ends where p+1 starts
    nxt = seg.set_index("segment_id").geometry
    multi = seg[seg["part"] < seg["n_parts"] - 1]
    for sid, g in zip(multi["segment_id"].head(50), multi.geometry.head(50)):
        head, _, part = sid.rpartition(":")
        assert shapely.Point(g.coords[-1]).distance(shapely.Point(nxt[f"{head}:{int(part) + 1}"].coords[0])) < 1e-9


def test_ids_derive_from_osm_identities(con):
    rows = con.execute("SELECT segment_id, osm_way_id, from_node, to_node, part, osm_way_ids FROM segments").fetchall()
    for sid, way, u, v, part, ways in rows:
        assert sid.split("~")[0].rsplit(":", 1)[0] == f"{way}:{u}-{v}" and sid.endswith(f":{part}")
        assert way == min(ways)


def test_reverse_twins_and_successor_rule(con):
    seg = con.execute(
        "SELECT segment_id, from_node, to_node, part, n_parts, oneway, reverse_segment_id FROM segments"
    ).df().set_index("segment_id")
    twins = seg["reverse_segment_id"].dropna()
    assert len(twins) > 100
    assert (seg.loc[twins.to_numpy(), "reverse_segment_id"].to_numpy() == twins.index.to_numpy()).all()
    assert seg.loc[twins.index, "oneway"].eq(False).all()
    succ = con.execute("SELECT segment_id, next_segment_id FROM segment_successors").df()
    exits = seg[seg["part"] == 0].groupby("from_node").size()
    uturns = succ[succ["next_segment_id"] == seg.loc[succ["segment_id"], "reverse_segment_id"].to_numpy()]
    # a U-turn onto the twin only where the twin is the single way on
    for sid in uturns["segment_id"]:
        assert exits.get(seg.at[sid, "to_node"], 0) == 1, sid
    # ... and at every dead end of a two-way road it is there
    last = seg[(seg["part"] == seg["n_parts"] - 1) & seg["reverse_segment_id"].notna()]
    dead = last[last["to_node"].map(exits).fillna(0) == 1]
    assert set(dead.index) <= set(uturns["segment_id"])
    # inside an edge, part p is followed by p + 1 only
    inner = seg[seg["part"] < seg["n_parts"] - 1]
    got = succ[succ["segment_id"].isin(inner.index)].groupby("segment_id")["next_segment_id"].apply(list)
    for sid, nxt in got.items():
        head, _, p = sid.rpartition(":")
        assert nxt == [f"{head}:{int(p) + 1}"]
    # the last part joins every exit of its end node but the twin
    some = last.head(40)
    for sid, row in some.iterrows():
        expected = set(seg[(seg["part"] == 0) & (seg["from_node"] == row["to_node"])].index)
        if len(expected) > 1:
            expected.discard(row["reverse_segment_id"])
        assert set(succ.loc[succ["segment_id"] == sid, "next_segment_id"]) == expected


def test_meta_fingerprint_and_run_row(con):
    from pipeline.network import metric_crs, network_fingerprint, sumo_net_path

    meta = dict(con.execute("SELECT key, value FROM network_meta").fetchall())
    for key in ("source_path", "source_sha256", "max_segment_m", "crs", "sumo_net", "fingerprint", "built_at"):
        assert meta.get(key), key
    assert meta["fingerprint"] == network_fingerprint(con)
    assert metric_crs(con).startswith("EPSG:326")
    assert sumo_net_path(con).stat().st_size > 100_000
    status, rows_out = con.execute(
        "SELECT status, rows_out FROM runs WHERE stage = 'network' ORDER BY run_id DESC LIMIT 1"
    ).fetchone()
    assert status == "ok" and rows_out == con.execute("SELECT count(*) FROM segments").fetchone()[0]


def test_segment_graph_is_the_successor_relation(con):
    from pipeline.network import segment_graph

    g = segment_graph(con)
    assert g.number_of_nodes() == con.execute("SELECT count(*) FROM segments").fetchone()[0]
    assert g.number_of_edges() == con.execute("SELECT count(*) FROM segment_successors").fetchone()[0]
    assert all("length_m" in d for _, d in g.nodes(data=True))


def test_sumo_mapping_ranges_and_coverage(con):
    from pipeline.network import load_sumo_net, network_info

    assert network_info(con)["sumo_coverage"] >= 0.95
    m = con.execute(
        "SELECT m.*, s.length_m FROM segment_sumo m JOIN segments s USING (segment_id)"
    ).df()
    assert (m["seg_start_m"] >= -1e-9).all() and (m["seg_end_m"] <= m["length_m"] + 1e-6).all()
    assert (m["seg_end_m"] > m["seg_start_m"]).all()
    assert np.allclose(m.groupby("segment_id")["overlap_m"].sum().clip(upper=None),
                       m.groupby("segment_id")["overlap_m"].sum())
    net = load_sumo_net(con)
    lane_len = m["sumo_edge_id"].map(lambda e: net.getEdge(e).getLength())
    assert (m["edge_start_m"] >= 0).all() and (m["edge_end_m"] <= lane_len + 1e-6).all()
    assert (m["edge_end_m"] >= m["edge_start_m"]).all()
    assert m["way_match"].mean() > 0.9


def test_sumo_mapping_keeps_each_edge_to_its_own_segments(con):
    """An edge that carries its own way's segments carries no other way's, and no sliver of a
    segment that lies beyond the edge's end (both put a car at joined junctions on a segment
    that leaves the junction another way)."""
    m = con.execute("SELECT * FROM segment_sumo").df()
    own = m.groupby("sumo_edge_id")["way_match"].transform("max")
    assert not (own & ~m["way_match"]).any()


def test_mapping_drops_foreign_rows_and_past_end_slivers():
    import pandas as pd

    from pipeline.network.sumo_build import _drop_foreign_on_own_edges, _drop_past_end

    rows = pd.DataFrame({
        "segment_id": ["own", "connector", "before", "renamed", "stub"],
        "sumo_edge_id": ["E", "E", "E", "R", "S"],
        "way_match": [True, False, True, False, True],
        "past_end": [False, False, True, False, True],
    })
    kept = _drop_foreign_on_own_edges(_drop_past_end(rows))
    # E keeps its own segment; R (no way-matched row: netconvert renamed it) and the stub S
    # (only slivers: a short edge inside one long segment) keep theirs
    assert kept["segment_id"].tolist() == ["own", "renamed", "stub"]
    assert "past_end" not in kept


def test_sumo_position_lookup_lands_on_the_segment(con):
    """A SUMO lane position converted to (segment, offset) is within metres of the same place."""
    from pipeline.network import SumoPositionMapper, segments_for_sumo_position
    from pipeline.network.check import position_roundtrip

    q = position_roundtrip(con, samples=200, seed=1)
    assert q["n"] == 200 and q["same_segment"] >= 0.98
    assert q["median_m"] < 5.0 and q["p90_m"] < 12.0
    mapper = SumoPositionMapper(con)
    edge, e0, e1, sid = con.execute(
        "SELECT sumo_edge_id, edge_start_m, edge_end_m, segment_id FROM segment_sumo "
        "WHERE edge_end_m - edge_start_m > 10 ORDER BY segment_id LIMIT 1"
    ).fetchone()
    got = mapper.lookup(edge, e0 + 1.0)
    assert got == segments_for_sumo_position(con, edge, e0 + 1.0) and got[0] == sid
    assert mapper.lookup(edge, e0 + 2.0)[1] > got[1]  # offsets grow along the edge
    assert mapper.lookup(":junction_0", 1.0) is None and mapper.lookup("no-such-edge", 1.0) is None
    # and back: segment offset -> SUMO position -> the same segment and offset
    for sid, s0, s1 in con.execute(
        "SELECT segment_id, seg_start_m, seg_end_m FROM segment_sumo WHERE seg_end_m - seg_start_m > 10 "
        "ORDER BY segment_id LIMIT 50"
    ).fetchall():
        off = 0.5 * (s0 + s1)
        edge, pos = mapper.to_sumo(sid, off)
        back, off2 = mapper.lookup(edge, pos)
        assert back == sid and abs(off2 - off) < 0.5
    assert mapper.to_sumo("no-such-segment", 1.0) is None


def test_sumo_route_for_a_segment_walk_is_connected(con):
    from pipeline.network import sumo_route_for_segments
    from pipeline.network.check import route_connectivity

    q = route_connectivity(con, walks=30, steps=15, seed=3)
    assert q["pairs"] > 100 and q["connected"] > 0.98 and q["connected"] >= q["connected_raw"]
    assert 0.6 < q["length_ratio"] < 1.2  # no detours (below 1: SUMO edges stop at junction areas)
    assert sumo_route_for_segments(con, []) == []


def test_info_and_export_through_the_cli(helsinki_network, tmp_path, kerb):
    import geopandas as gpd

    cp = kerb("network", "info", "--json", db=helsinki_network)
    assert cp.returncode == 0, cp.stderr
    info = json.loads(cp.stdout)
    assert info["segments"] > 300 and len(info["bbox"]) == 4 and 0.95 <= info["sumo_coverage"] <= 1
    out = tmp_path / "segments.parquet"
    cp = kerb("network", "export", "--out", str(out), db=helsinki_network)
    assert cp.returncode == 0, cp.stderr
    gdf = gpd.read_parquet(out)
    assert gdf.crs.to_epsg() == 4326 and len(gdf) == info["segments"]
    assert gdf["segment_id"].is_unique and gdf.geometry.geom_type.eq("LineString").all()
    b = gdf.total_bounds
    assert np.allclose(b, info["bbox"], atol=1e-9)
