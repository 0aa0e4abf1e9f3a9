"""A real Kubicka benchmark track (real GPS, hand-checked route) through the kerb pipeline."""

from __future__ import annotations

import numpy as np

from tests.conftest import shared_path


def test_kubicka_track_matches_its_true_route(tmp_path):
    from tests.kubicka import load_track, write_osm_xml
    from pipeline.match.evaluate import score_trip
    from pipeline.match.matcher import HmmMatcher

    folder = shared_path("data", "kubicka", "00000005")
    osm = write_osm_xml(folder, tmp_path / "x.osm")
    text = osm.read_text()
    n_arcs = sum(1 for _ in open(folder / "00000005.arcs"))
    assert text.count("<way ") == n_arcs and "id='1'" in text  # ids start at 1: OSM ids are positive

    tr = load_track(folder, tmp_path / "work")
    assert len(tr.truth) > 20 and np.all(np.diff(tr.t) > 0)
    r = HmmMatcher(tr.net).match("kubicka", "00000005", tr.t, tr.lon, tr.lat)
    s = score_trip([x[1] for x in r.rows], tr.truth, dict(enumerate(tr.net.length)),
                   [x[5] for x in r.rows], tr.truth_fraction)
    assert r.status in ("ok", "split")
    assert s["precision"] >= 0.97 and s["recall"] >= 0.97
