"""Pedestrian density d_s: Dublin footfall counters, plain CSV, SUMO edgeData; bad input."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from pipeline.db import connect
from pipeline.ingest.density.footfall import match_counters, normalise_name
from tests.support import shared_path

CORE = (53.338, 53.374, -6.284, -6.224)


@pytest.fixture(scope="module")
def dublin_network(tmp_path_factory):
    """The real Dublin extract's drivable network (no SUMO net: placement needs only geometry)."""
    from pipeline.network import build_network

    pbf = shared_path("data", "dublin", "dublin.osm.pbf")
    db = tmp_path_factory.mktemp("dublin") / "kerb.duckdb"
    con = connect(db)
    build_network(con, pbf, build_sumo=False)
    con.close()
    return db


def test_counter_names_match_up_to_spelling():
    cols = ["Grafton Street/CompuB", "Dawson Street/Molesworth Pedestrian", "Liffey st/Halfpenny Bridge ", "Nowhere"]
    locs = ["Grafton st/CompuB", "Dawson st/Molesworth", "Liffey Street/Halfpeny Bridge", "Somewhere else"]
    pairs, no_loc, no_counts = match_counters(cols, locs)
    assert pairs == {cols[0]: locs[0], cols[1]: locs[1], cols[2]: locs[2]}
    assert no_loc == ["Nowhere"] and no_counts == ["Somewhere else"]
    assert normalise_name("O'Connell Street") == normalise_name("oconnell st")


def test_dublin_footfall_density(dublin_network, tmp_path, kerb):
    ff = shared_path("data", "dublin", "footfall_2023_hourly.csv")
    db = tmp_path / "kerb.duckdb"
    shutil.copyfile(dublin_network, db)
    cp = kerb("ingest", "density", str(ff), "--json", db=db, check=True)
    r = json.loads(cp.stdout)
    assert r["format"] == "footfall" and r["files"] == 1 and r["segments"] > 500
    # All 20 located counters match a column; the other columns are reported and quarantined.
    assert r["locations_without_counts"] == [] and r["counters_in_file"] == 38
    assert len(r["counters_without_location"]) == 18 and r["rows_bad"] >= 18
    # Spot check: the O'Connell Street counter lands on O'Connell Street.
    by = {c["counter"]: c for c in r["counters"]}
    assert "O'Connell Street" in by["O'Connell st/Princes st North"]["nearest_name"]
    assert by["D'olier st/Burgh Quay"]["nearest_name"] == "D'Olier Street"
    named = [c for c in r["counters"] if c["n_segments"]]
    hits = [c for c in named if any(normalise_name(n).split()[0] in normalise_name(c["counter"])
                                    for n in c["names_within_50m"])]
    assert len(hits) >= 0.7 * len(named)

    con = connect(db, read_only=True)
    # Hour-of-week profile of the busiest segment: 168 hours, busier by day than at 4 am.
    busiest = con.execute("SELECT segment_id FROM pedestrian_density GROUP BY 1 ORDER BY sum(persons) DESC LIMIT 1").fetchone()[0]
    prof = dict(con.execute("SELECT how, persons FROM pedestrian_density_week WHERE segment_id = ?", [busiest]).fetchall())
    assert sorted(prof) == list(range(168))
    assert prof[4 * 24 + 13] > 3 * prof[4 * 24 + 4]  # Friday 13:00 vs Friday 04:00
    # Coverage of the core box (segments whose midpoint lies in it).
    import geopandas as gpd
    import shapely

    from pipeline.network.store import segments_frame

    g = segments_frame(con)
    mid = gpd.GeoSeries(shapely.line_interpolate_point(g.geometry.values, 0.5, normalized=True))
    core = g[mid.y.between(CORE[0], CORE[1]) & mid.x.between(CORE[2], CORE[3])]
    with_d = {x[0] for x in con.execute("SELECT DISTINCT segment_id FROM pedestrian_density").fetchall()}
    assert core.segment_id.isin(with_d).mean() > 0.2
    assert con.execute("SELECT min(persons) FROM pedestrian_density").fetchone()[0] >= 0
    con.close()
    again = json.loads(kerb("ingest", "density", str(ff), "--json", db=db, check=True).stdout)
    assert again["files_skipped_as_already_ingested"] == 1


@pytest.fixture
def two_points(helsinki_network):
    """Midpoints of two Helsinki segments more than 1 km apart, and their ids."""
    import shapely

    from pipeline.network.store import metric_crs, segments_frame

    con = connect(helsinki_network, read_only=True)
    g = segments_frame(con)
    m = g.to_crs(metric_crs(con))
    con.close()
    a = 0
    far = m.geometry.distance(m.geometry.iloc[a].centroid)
    b = int(far.idxmax())
    assert far.iloc[b] > 1000  # beyond two 450 m cut-offs
    pts = [shapely.line_interpolate_point(g.geometry.iloc[i], 0.5, normalized=True) for i in (a, b)]
    return [(p.y, p.x) for p in pts], g.segment_id.iloc[a], g.segment_id.iloc[b]


def test_bad_footfall_input_is_quarantined_not_zero(helsinki_network_copy, two_points, tmp_path, kerb):
    (la, lo_a), (lb, lo_b) = two_points[0]
    locs = tmp_path / "locs.csv"
    locs.write_text("Counter Locations,Latitude,Longitude\n"
                    f"Alpha st/North,{la},{lo_a}\nBeta Road,{lb},{lo_b}\nGhost Lane,{la},{lo_a}\nBroken,abc,1\n")
    ff = tmp_path / "ff.csv"
    ff.write_text(
        "Time,Alpha Street/North,Alpha Street/North IN,Alpha Street/North OUT,Beta rd,Unknown counter\n"
        "02/01/2023 08:00,100,60,40,50,7\n"
        "02/01/2023 09:00,,,,80,7\n"         # no reading for Alpha at 9: missing, not zero
        "02/01/2023 10:00,-5,,,x12,7\n"      # negative and non-numeric: quarantined
        "31/02/2023 10:00,1,,,1,1\n"         # impossible date
    )
    cp = kerb("ingest", "density", str(ff), "--locations", str(locs), "--json", db=helsinki_network_copy, check=True)
    r = json.loads(cp.stdout)
    assert r["counters_without_location"] == ["Unknown counter"]
    assert r["locations_without_counts"] == ["Ghost Lane"]
    con = connect(helsinki_network_copy, read_only=True)
    reasons = [x[0] for x in con.execute("SELECT reason FROM quarantine ORDER BY reason").fetchall()]
    assert any("negative count" in x for x in reasons) and any("is not a number" in x for x in reasons)
    assert any("Unknown counter" in x for x in reasons) and any("Ghost Lane" in x for x in reasons)
    assert any("DD/MM/YYYY" in x for x in reasons) and any("latitude" in x for x in reasons)
    seg_a, seg_b = two_points[1], two_points[2]
    da = dict(con.execute("SELECT hour, persons FROM pedestrian_density WHERE segment_id = ?", [seg_a]).fetchall())
    db_ = dict(con.execute("SELECT hour, persons FROM pedestrian_density WHERE segment_id = ?", [seg_b]).fetchall())
    assert da == pytest.approx({8: 100.0}, rel=1e-3)       # hours 9 and 10 unknown, no row
    assert db_ == pytest.approx({8: 50.0, 9: 80.0}, rel=1e-3)
    # Distance decay: a segment 200 m from Alpha gets exp(-200²/2σ²) of its count, none beyond 450 m.
    ws = con.execute("SELECT max(persons), count(*) FROM pedestrian_density WHERE hour = 8").fetchone()
    assert ws[0] <= 100.0 + 1e-6 and ws[1] > 2
    con.close()


def test_density_csv_and_edgedata(helsinki_network_copy, tmp_path, kerb):
    con = connect(helsinki_network_copy, read_only=True)
    (s1, e1), (s2, e2) = con.execute(
        "SELECT segment_id, min(sumo_edge_id) FROM segment_sumo GROUP BY 1 ORDER BY 1 LIMIT 2").fetchall()
    con.close()
    csvf = tmp_path / "d.csv"
    csvf.write_text(f"segment_id,hour,persons\n{s1},8,12.5\n{s1},9,0\n{s2},8,3\n"
                    f"no-such-segment,8,4\n{s2},25,1\n{s2},9,-3\n{s2},10,many\n{s1},8,99\n")
    r = json.loads(kerb("ingest", "density", str(csvf), "--json", db=helsinki_network_copy, check=True).stdout)
    assert (r["format"], r["rows_ok"], r["rows_bad"]) == ("csv", 3, 5)
    con = connect(helsinki_network_copy, read_only=True)
    got = {(s, h): p for s, h, p in con.execute("SELECT segment_id, hour, persons FROM pedestrian_density").fetchall()}
    assert got == {(s1, 8): 12.5, (s1, 9): 0.0, (s2, 8): 3.0}  # a stated zero stays a zero
    reasons = " | ".join(x[0] for x in con.execute("SELECT reason FROM quarantine").fetchall())
    for why in ("does not exist", "out of range", "negative", "not a number", "given twice"):
        assert why in reasons
    con.close()

    xml = tmp_path / "persons.xml"
    xml.write_text(
        '<meandata>\n'
        f'  <interval begin="28800" end="32400" id="ped">\n'
        f'    <edge id="{e1}" sampledSeconds="360" entered="30" departed="6" left="36"/>\n'
        '    <edge id=":junction_0" sampledSeconds="5" entered="2"/>\n'
        '    <edge id="not_an_edge" sampledSeconds="5" entered="2"/>\n'
        '  </interval>\n'
        f'  <interval begin="32400" end="34200" id="ped">\n'
        f'    <edge id="{e1}" sampledSeconds="100" entered="10"/>\n'
        '  </interval>\n</meandata>\n')
    r = json.loads(kerb("ingest", "density", str(xml), "--json", db=helsinki_network_copy, check=True).stdout)
    assert r["format"] == "edgedata" and r["unknown_edges"] == ["not_an_edge"] and r["internal_edge_rows_skipped"] == 1
    con = connect(helsinki_network_copy, read_only=True)
    got = dict(con.execute("SELECT hour, persons FROM pedestrian_density WHERE segment_id = ? AND source = 'edgedata'",
                           [s1]).fetchall())
    con.close()
    # Hour 8: 36 persons; hour 9: 10 in half an hour = 20 per hour.
    assert got == pytest.approx({8: 36.0, 9: 20.0})
    bad = kerb("ingest", "density", str(tmp_path / "missing.csv"), db=helsinki_network_copy)
    assert bad.returncode == 2 and "missing.csv" in bad.stderr and "Traceback" not in bad.stderr


def test_dublin_counters_against_the_osm_proxy(dublin_network):
    """On the real Dublin extract and counters: every counter placed on the network gets
    features and a mean day, and the held-out rank correlation is computed (and positive)."""
    from pipeline.ingest.density import osm as dosm
    from pipeline.ingest.density import osm_fit as fit

    d = shared_path("data", "dublin")
    con = connect(dublin_network, read_only=True)
    feats = dosm.place_features(con, dosm.read_places(d / "dublin.osm.pbf"))
    cd = fit.counter_data(con, d / "footfall_2023_hourly.csv", d / "footfall_counter_locations.csv", feats, 100.0)
    con.close()
    assert len(cd.counters) >= 10 and cd.features.shape == (len(cd.counters), len(dosm.KINDS))
    assert (cd.features.sum(axis=1) > 0).all()
    ev = fit.evaluate(cd)
    assert 0.0 < ev["spearman_cells_held_out"] <= ev["spearman_cells_in_sample"] + 0.05
    assert all(np.isfinite(v) for k, v in ev.items() if k.startswith("spearman"))
