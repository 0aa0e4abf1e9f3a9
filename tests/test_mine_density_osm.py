"""The OpenStreetMap pedestrian-density proxy: places, features, ingest, config, the fit."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.db import connect
from pipeline.ingest.density import osm as dosm
from pipeline.ingest.density import osm_fit as fit
from pipeline.validate.proxy import plan_exposure


def test_place_kinds_follow_the_documented_tags():
    assert dosm.place_kind({"shop": "bakery"}) == "shop"
    assert dosm.place_kind({"amenity": "cafe"}) == "food"
    assert dosm.place_kind({"amenity": "school"}) == "school"
    assert dosm.place_kind({"amenity": "pharmacy"}) == "amenity"
    assert dosm.place_kind({"highway": "bus_stop"}) == "transit"
    assert dosm.place_kind({"railway": "tram_stop"}) == "transit"
    assert dosm.place_kind({"highway": "crossing"}) == "crossing"
    assert dosm.place_kind({"highway": "footway", "footway": "crossing"}) == "crossing"
    assert dosm.place_kind({"highway": "footway"}) == "footway"
    assert dosm.place_kind({"entrance": "main"}) == "entrance"
    # street furniture and car infrastructure are not places people walk to
    for tags in ({"amenity": "bench"}, {"amenity": "parking"}, {"highway": "residential"}, {}):
        assert dosm.place_kind(tags) is None


def test_prior_profiles_are_day_shapes():
    for k, v in dosm.PRIOR_PROFILES.items():
        v = np.array(v)
        assert v.shape == (24,) and v.max() == pytest.approx(1.0, abs=1e-3) and v.min() >= 0, k
        assert v[3] < 0.2 * v.max(), f"{k}: busy at 3 h"
    shop, transit = np.array(dosm.PRIOR_PROFILES["shop"]), np.array(dosm.PRIOR_PROFILES["transit"])
    assert shop[14] > shop[8] and transit[8] > transit[11]


def test_osm_proxy_on_helsinki(helsinki_network_copy, helsinki_pbf, kerb):
    db = helsinki_network_copy
    places = dosm.read_places(helsinki_pbf)
    counts = places["kind"].value_counts()
    assert set(counts.index) >= {"shop", "food", "transit", "footway", "crossing", "entrance"}
    cp = kerb("--json", "ingest", "density", "--from-osm", db=db)
    assert cp.returncode == 0, cp.stderr
    r = json.loads(cp.stdout)
    con = connect(db, read_only=True)
    n_seg = con.execute("SELECT count(*) FROM segments").fetchone()[0]
    d = con.execute("SELECT segment_id, hour, persons, source FROM pedestrian_density").df()
    con.close()
    assert r["format"] == "osm" and r["rows_ok"] == len(places) and r["segments"] == n_seg
    assert len(d) == 24 * n_seg and set(d["source"]) == {"osm"}
    assert np.isfinite(d["persons"]).all() and (d["persons"] >= 0).all()
    by_hour = d.groupby("hour")["persons"].sum()
    assert by_hour[13] > 3 * by_hour[3], "the proxy must be shaped over the day"
    # central Helsinki: every segment has places near it, but not equally many
    tot = d.groupby("segment_id")["persons"].sum()
    assert 0 < r["segments_with_places"] <= n_seg and tot.min() < 0.3 * tot.max()
    # the segment nearest the most shops is busier at 14 h than the median segment
    con = connect(db, read_only=True)
    feats = dosm.place_features(con, places)
    con.close()
    top = feats["shop"].idxmax()
    at14 = d[d["hour"] == 14].set_index("segment_id")["persons"]
    assert at14[top] > at14.median()
    again = json.loads(kerb("--json", "ingest", "density", "--from-osm", db=db).stdout)
    assert again["files_skipped_as_already_ingested"] == 1


def test_osm_proxy_bad_input(helsinki_network_copy, tmp_path, kerb):
    db = helsinki_network_copy
    cp = kerb("ingest", "density", "--from-osm", "--osm", str(tmp_path / "missing.osm.pbf"), db=db)
    assert cp.returncode != 0 and "missing.osm.pbf" in cp.stderr and "Traceback" not in cp.stderr
    assert len(cp.stderr.strip().splitlines()) == 1
    junk = tmp_path / "junk.osm.pbf"
    junk.write_bytes(b"not a pbf at all")
    cp = kerb("ingest", "density", "--from-osm", "--osm", str(junk), db=db)
    assert cp.returncode != 0 and "junk.osm.pbf" in cp.stderr and "Traceback" not in cp.stderr
    bad = tmp_path / "profile.json"
    bad.write_text('{"b": {"shop": [1, 2]}}')
    cp = kerb("ingest", "density", "--from-osm", "--profile", str(bad), db=db)
    assert cp.returncode != 0 and "profile.json" in cp.stderr and "Traceback" not in cp.stderr
    cp = kerb("ingest", "density", "counts.csv", "--from-osm", db=db)
    assert cp.returncode != 0 and "not both" in cp.stderr
    cp = kerb("ingest", "density", db=db)
    assert cp.returncode != 0 and "--from-osm" in cp.stderr


def test_config_density_osm_and_budget_share(tmp_path):
    from pipeline.errors import KerbError
    from pipeline.nightly.config import load_config

    osm = tmp_path / "city.osm.pbf"
    osm.write_bytes(b"x")
    (tmp_path / "inbox").mkdir()
    base = f'[network]\nosm = "{osm.name}"\n[[vehicles]]\nid = "c"\ninbox = "inbox"\ngps = ["*.csv"]\n'
    cfg = tmp_path / "kerb.toml"
    cfg.write_text(base + "[[density]]\nosm = true\n")
    c = load_config(cfg)
    assert c.density[0].osm == osm and c.density[0].files() == [osm]
    assert c.budget_kwh == pytest.approx(0.22)           # the paper's 5 % of 4.4 kWh
    cfg.write_text(base + "[plan]\nbattery_kwh = 10.0\nbudget_share = 0.1\n")
    assert load_config(cfg).budget_kwh == pytest.approx(1.0)
    for bad, what in (("[[density]]\nosm = true\npath = 'x.csv'\n", "no path"),
                      ("[plan]\nbudget_share = 0.1\nbudget_kwh = 0.3\n", "not both"),
                      ("[plan]\nbudget_share = 2.0\n", "at most 1"),
                      ("[[density]]\nosm = 3\n", r"density\[0\]\.osm: expected bool")):
        cfg.write_text(base + bad)
        with pytest.raises(KerbError, match=what):
            load_config(cfg)


def test_fit_recovers_a_known_profile_and_holds_out_counters():
    """Counters generated from a known B (plus noise): the fit ranks held-out counters' hours
    as the truth does, and better than the day shape alone."""
    rng = np.random.default_rng(3)
    n, K = 30, len(dosm.KINDS)
    truth = np.array([dosm.PRIOR_PROFILES[k] for k in dosm.KINDS]).T * rng.uniform(0.5, 5.0, K)
    F = rng.gamma(1.5, 10.0, (n, K))
    Y = F @ truth.T * rng.lognormal(0.0, 0.15, (n, 24))
    Y[0, 5] = np.nan  # a missing hour is skipped, not read as 0
    cd = fit.CounterData([f"c{i}" for i in range(n)], [f"s{i}" for i in range(n)], F, Y)
    ev = fit.evaluate(cd)
    assert ev["spearman_cells_held_out"] > 0.9
    assert ev["spearman_cells_held_out"] > ev["spearman_cells_day_shape_only_held_out"]
    assert ev["spearman_counters_held_out"] > 0.7
    b = ev["profile"].b.to_numpy()
    assert np.isfinite(b).all() and (b >= 0).all()


def test_plan_exposure_scores_both_plans_on_the_scoring_density():
    from pipeline.validate.strategies import PlanData

    # two routes from o: the dense street d1 is on route A only
    routes = [("A", ("o", "d1", "a2"), 3.0), ("B", ("o", "b1", "b2"), 1.0)]
    e = {s: 0.05 for s in ("o", "d1", "a2", "b1", "b2")}
    truth = {s: np.full(24, v) for s, v in (("o", 1.0), ("d1", 100.0), ("a2", 1.0), ("b1", 1.0), ("b2", 1.0))}
    wrong = {s: np.full(24, v) for s, v in (("o", 1.0), ("d1", 1.0), ("a2", 1.0), ("b1", 100.0), ("b2", 1.0))}
    pdata = PlanData(routes=routes, e_mean=e, e_max=e, density=truth)
    good = plan_exposure(pdata, truth, truth, 0.05, [12])
    bad = plan_exposure(pdata, wrong, truth, 0.05, [12])
    assert good["reduction_plan_on_proxy"] == pytest.approx(good["reduction_plan_on_counters"])
    assert good["reduction_plan_on_counters"] > 0.5
    assert bad["reduction_plan_on_proxy"] < good["reduction_plan_on_counters"]
    assert bad["share_of_counter_plan_reduction"] < 0.5


def test_the_shipped_profile_is_found():
    """The Dublin-fitted profile the repository ships is the default, not the prior shapes (a
    module move once lost its path, and the proxy silently fell back to the prior)."""
    assert dosm.PROFILE_FILE.is_file(), dosm.PROFILE_FILE
    assert dosm.load_profile().source != dosm.prior_profile().source
