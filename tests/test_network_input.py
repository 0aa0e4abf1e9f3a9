"""Network stage inputs: every OSM format, id stability across rebuilds and edits, bad input via the CLI."""

from __future__ import annotations

import duckdb
import numpy as np
import pytest
import shapely

from pipeline.network.osm import copy_osm as _copy_osm
from pipeline.network.segments import independent_ways


def _ids(path) -> set[str]:
    from pipeline.network import prepare_network

    prep = prepare_network(path, 100.0, build_sumo=False)
    try:
        return set(prep.segments["segment_id"])
    finally:
        prep.cleanup()


@pytest.fixture(scope="module")
def built_ids(helsinki_network) -> set[str]:
    con = duckdb.connect(str(helsinki_network), read_only=True)
    try:
        return {r[0] for r in con.execute("SELECT segment_id FROM segments").fetchall()}
    finally:
        con.close()


@pytest.mark.parametrize("suffix", [".osm", ".osm.gz", ".osm.bz2"])
def test_every_format_gives_the_same_segments(helsinki_pbf, built_ids, tmp_path, suffix):
    """The .pbf built in the session fixture and its XML/gz/bz2 copies give identical ids."""
    copy = _copy_osm(helsinki_pbf, tmp_path / f"helsinki{suffix}")
    assert _ids(copy) == built_ids


def test_deleting_a_far_away_way_changes_only_its_own_ids(helsinki_pbf, helsinki_network, built_ids, tmp_path):
    con = duckdb.connect(str(helsinki_network), read_only=True)
    seg = con.execute("SELECT segment_id, osm_way_id, osm_way_ids, from_node, to_node, geometry FROM segments").df()
    con.close()
    candidates = independent_ways(seg)
    assert candidates, "no removable way in the Helsinki extract"
    # the candidate farthest from the network's centre ("far away")
    mid = shapely.centroid(shapely.from_wkb(seg["geometry"].map(bytes).to_numpy()))
    cx, cy = shapely.get_x(mid), shapely.get_y(mid)
    seg["d"] = np.hypot(cx - cx.mean(), cy - cy.mean())
    way = int(seg[seg["osm_way_id"].isin(candidates)].groupby("osm_way_id")["d"].mean().idxmax())
    edited = _copy_osm(helsinki_pbf, tmp_path / "edited.osm.pbf", keep=lambda o: not (o.is_way() and o.id == way))
    after = _ids(edited)
    own = set(seg.loc[seg["osm_way_id"] == way, "segment_id"])
    assert own and built_ids - after == own
    assert after - built_ids == set()
    # building the unedited file again gives the same ids as the session build
    assert _ids(helsinki_pbf) == built_ids


def _db_state(db):
    con = duckdb.connect(str(db), read_only=True)
    try:
        return (
            con.execute("SELECT value FROM network_meta WHERE key = 'fingerprint'").fetchone(),
            [con.execute(f"SELECT count(*) FROM {t}").fetchone()[0]
             for t in ("segments", "segment_successors", "segment_sumo", "network_meta", "runs")],
        )
    finally:
        con.close()


def test_bad_inputs_fail_in_one_line_and_leave_the_db_as_it_was(helsinki_pbf, helsinki_network_copy, tmp_path,
                                                               kerb):
    empty = tmp_path / "empty.osm"
    empty.write_bytes(b"")
    text = tmp_path / "notes.osm"
    text.write_text("these are my notes, not OpenStreetMap\n")
    truncated = tmp_path / "truncated.osm.pbf"
    truncated.write_bytes(helsinki_pbf.read_bytes()[:250_000])
    roadless = _copy_osm(helsinki_pbf, tmp_path / "buildings.osm.pbf",
                         keep=lambda o: not o.is_way() or "highway" not in o.tags)
    cases = [
        ([str(empty)], "empty"),
        ([str(truncated)], "truncated.osm.pbf"),
        ([str(text)], "notes.osm"),
        ([str(roadless)], "no drivable road"),
        ([str(helsinki_pbf), "--max-segment-m", "-5"], "--max-segment-m"),
        ([str(helsinki_pbf), "--max-segment-m", "0"], "--max-segment-m"),
        ([str(tmp_path / "missing.osm.pbf")], "no such file"),
    ]
    before = _db_state(helsinki_network_copy)
    fresh = tmp_path / "fresh.duckdb"
    runs = [(args, needle, helsinki_network_copy) for args, needle in cases]
    runs.append((*cases[3], fresh))  # the most expensive failure (a whole read), on no database
    for args, needle, db in runs:
        cp = kerb("network", "build", *args, db=db)
        assert cp.returncode != 0, args
        lines = cp.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("kerb: error: "), cp.stderr
        assert needle in lines[0] and "Traceback" not in cp.stderr
        assert _db_state(helsinki_network_copy) == before, args
    assert not fresh.exists()  # bad input never creates a database either


def test_info_without_a_network_is_a_clear_error(tmp_path, kerb):
    from pipeline.db import connect

    db = tmp_path / "empty.duckdb"
    connect(db).close()
    cp = kerb("network", "info", db=db)
    assert cp.returncode != 0 and "run `kerb network build" in cp.stderr and "Traceback" not in cp.stderr


def test_a_rebuild_replaces_every_network_table(helsinki_pbf, helsinki_network_copy):
    from pipeline.db import connect
    from pipeline.network import build_network

    con = connect(helsinki_network_copy)
    try:
        before = con.execute("SELECT count(*) FROM segments").fetchone()[0]
        info = build_network(con, helsinki_pbf, max_segment_m=50.0, build_sumo=False)
        assert info["segments"] > before and info["max_segment_length_m"] <= 50.0 + 1e-3
        assert con.execute("SELECT max(length_m) FROM segments").fetchone()[0] <= 50.0 + 1e-3
        assert con.execute("SELECT count(*) FROM segment_sumo").fetchone()[0] == 0
        assert con.execute(
            "SELECT count(*) FROM segment_successors x LEFT JOIN segments s USING (segment_id) WHERE s.segment_id IS NULL"
        ).fetchone()[0] == 0
        assert info["sumo_coverage"] is None and info["max_segment_m"] == 50.0
        assert con.execute("SELECT count(*) FROM runs WHERE stage = 'network' AND status = 'ok'").fetchone()[0] == 2
    finally:
        con.close()
