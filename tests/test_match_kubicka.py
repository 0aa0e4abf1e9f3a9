"""Kubicka benchmark tracks (real GPS, hand-checked route) through the kerb pipeline, and the
benchmark's truth: a road the track drives both ways is true in each direction only where it
was driven that way."""

from __future__ import annotations

import numpy as np
import shapely

from pipeline.match.evaluate import score_trip
from pipeline.match.matcher import HmmMatcher
from tests.kubicka import load_track, write_osm_xml
from tests.support import shared_path


def test_kubicka_track_matches_its_true_route(tmp_path):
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


def _write_track(folder, nodes, arcs, route):
    """A track folder in the benchmark's format (``.nodes``, ``.arcs``, ``.route``, ``.track``)."""
    name = folder.name
    folder.mkdir(parents=True)
    np.savetxt(folder / f"{name}.nodes", nodes, fmt="%.7f", delimiter="\t")
    np.savetxt(folder / f"{name}.arcs", np.asarray(arcs), fmt="%d", delimiter="\t")
    np.savetxt(folder / f"{name}.route", np.asarray(route), fmt="%d")
    pts = [nodes[arcs[a][0]] for a in route] + [nodes[arcs[route[-1]][1]]]
    np.savetxt(folder / f"{name}.track", [(lo, la, 10.0 * i) for i, (lo, la) in enumerate(pts)], fmt="%.7f")


def _driven_length_by_direction(tr, nodes):
    """Metres of truth per direction of travel (+1 east, -1 west) along an east-west street."""
    out = {1: 0.0, -1: 0.0}
    for i, f in zip(tr.truth, tr.truth_fraction):
        xy = shapely.get_coordinates(tr.net.lines[i])
        out[1 if xy[-1, 0] > xy[0, 0] else -1] += f * float(tr.net.length[i])
    return out


def test_truth_keeps_direction_on_a_road_driven_both_ways(tmp_path):
    """A street of 4 blocks (two one-way arcs a block): east over the first 2 blocks, then west
    over all 4. The eastbound truth is the 2 blocks driven east, not the 4 driven west."""
    lon0, lat0, step = 24.9400, 60.1700, 0.0018  # ~100 m a block at this latitude
    nodes = np.array([(lon0 + k * step, lat0) for k in range(5)])
    east = [(k, k + 1) for k in range(4)]   # arcs 0..3
    west = [(k + 1, k) for k in range(4)]   # arcs 4..7
    route = [0, 1, 7, 6, 5, 4]              # east 0->2, then west 4->0
    folder = tmp_path / "track" / "00000099"
    _write_track(folder, nodes, east + west, route)

    tr = load_track(folder, tmp_path / "work")
    block = float(tr.net.length.sum()) / 8  # the street is 4 blocks long, both ways
    got = _driven_length_by_direction(tr, nodes)
    assert abs(got[-1] - 4 * block) < 0.05 * block, got
    assert abs(got[1] - 2 * block) < 0.05 * block, got  # counting the westbound zone gave 4 blocks
