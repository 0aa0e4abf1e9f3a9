"""The SUMO route of a segment sequence drives that sequence (issue #13): no loop the segments do
not ask for, gap fills only where SUMO edges are not joined, pieces that only a detour reaches
left out and reported, the trip starting and ending inside its end segments. Real Helsinki net
(netconvert) and its segment mapping."""

from __future__ import annotations

import random

import duckdb
import pytest

from pipeline.network.sumo_lookup import SumoPositionMapper, load_sumo_net
from pipeline.network.sumo_route import DROP_PENALTY, route_for_segments, segments_on_route


@pytest.fixture(scope="module")
def con(helsinki_network):
    c = duckdb.connect(str(helsinki_network), read_only=True)
    yield c
    c.close()


@pytest.fixture(scope="module")
def graph(con):
    succ: dict[str, list[str]] = {}
    for a, b in con.execute("SELECT segment_id, next_segment_id FROM segment_successors ORDER BY 1, 2").fetchall():
        succ.setdefault(a, []).append(b)
    mapped = {r[0] for r in con.execute("SELECT DISTINCT segment_id FROM segment_sumo").fetchall()}
    return succ, mapped


#: Lane metres below which a mapped range is not driven as its segment (see segments_on_route).
SLIVER_M = 1.0


def driven_segments(mapper: SumoPositionMapper, route) -> list[str]:
    return segments_on_route(mapper, route.edges, route.depart_pos, route.arrival_pos, SLIVER_M)


def _walks(graph, n: int, steps: int, seed: int):
    succ, mapped = graph
    rng = random.Random(seed)
    starts = sorted(s for s in succ if s in mapped)
    got = 0
    while got < n:
        w = [rng.choice(starts)]
        while len(w) < steps and succ.get(w[-1]):
            nxt = [s for s in succ[w[-1]] if s not in w]  # no loops: a walk is a plain trip
            if not nxt:
                break
            w.append(rng.choice(nxt))
        if len(w) >= 6 and w[0] in mapped and w[-1] in mapped:
            got += 1
            yield w


def test_a_walk_route_drives_exactly_its_mapped_segments(con, graph):
    mapper, net = SumoPositionMapper(con), load_sumo_net(con)
    exact = total = 0
    for w in _walks(graph, 40, 14, seed=11):
        r = route_for_segments(con, w, net=net)
        assert r.edges, w
        for a, b in zip(r.edges, r.edges[1:]):  # drivable: every step joined by a connection
            assert net.getEdge(b) in net.getEdge(a).getOutgoing(), (w, a, b)
        dropped = {d for d, _ in r.dropped}
        want = [s for s in w if s not in r.unmapped and s not in dropped
                and any(e1 - e0 >= SLIVER_M for _, _, _, e0, e1 in mapper._by_segment[s])]
        got = driven_segments(mapper, r)
        total += 1
        exact += got == want
        # nothing the walk does not ask for, whatever else: gap fills only cross unmapped bits
        extra = [s for s in got if s not in w]
        assert len(extra) <= sum(len(f.edges) for f in r.fills), (w, extra, r.fills)
        assert all(f.kind == "mapping" for f in r.fills)  # a walk has no hole of its own
    # the rest: walks SUMO cannot follow (a turn netconvert forbids, a connection it lacks)
    assert exact >= 0.8 * total, (exact, total)


def test_a_hole_in_the_sequence_is_filled_and_counted_as_the_match_gap(con, graph):
    net = load_sumo_net(con)
    for w in _walks(graph, 30, 10, seed=5):
        holed = w[:3] + w[5:]
        r = route_for_segments(con, holed, net=net)
        if r.dropped or r.unmapped:
            continue
        assert any(f.kind == "match_gap" and f.after == w[2] and f.before == w[5] for f in r.fills), r.fills
        assert route_for_segments(con, w, net=net).edges == r.edges  # the hole filled by the walk itself
        return
    pytest.skip("no walk with a fillable hole on the Helsinki net")


def test_a_piece_reached_only_by_a_loop_is_left_out_and_reported(con, graph):
    """A stub the segments pass (a mis-matched branch at a fork) whose only way back onto the
    route is a loop is left out; the route goes straight on, as the driver did. Kept at any
    price (the old chaining), the same sequence drives the loop."""
    succ, mapped = graph
    net = load_sumo_net(con)

    def length(r):
        return sum(net.getEdge(e).getLength() for e in r.edges)

    for w in _walks(graph, 300, 8, seed=2):
        a, b, c = w[2], w[3], w[4]
        for x in succ.get(a, []):
            if x == b or x not in mapped or c in succ.get(x, []):
                continue
            seq = w[:3] + [x] + w[4:]
            r = route_for_segments(con, seq, net=net)
            if not r.dropped or r.unmapped:
                continue
            assert {d for d, _ in r.dropped} == {x}
            assert any(f.kind == "match_gap" for f in r.fills)  # x -> c is a hole of the sequence
            for p, q in zip(r.edges, r.edges[1:]):
                assert net.getEdge(q) in net.getEdge(p).getOutgoing()
            forced = route_for_segments(con, seq, net=net, drop_penalty=float("inf"))
            assert not forced.dropped
            kept_m = sum(s1 - s0 for s0, s1, *_ in SumoPositionMapper(con)._by_segment[x])
            assert length(forced) > length(r) + DROP_PENALTY * kept_m - 1e-6 > length(r)
            return
    pytest.skip("no fork with a stub that only a loop leaves on the Helsinki net")


def test_the_trip_starts_and_ends_inside_its_end_segments(con, graph):
    mapper, net = SumoPositionMapper(con), load_sumo_net(con)
    lengths = dict(con.execute("SELECT segment_id, length_m FROM segments").fetchall())
    for w in _walks(graph, 40, 10, seed=8):
        if lengths[w[0]] < 40 or lengths[w[-1]] < 40:
            continue
        r = route_for_segments(con, w, first_fraction=0.5, last_fraction=0.5, net=net)
        if r.unmapped or r.dropped:
            continue
        edge0, pos0 = mapper.to_sumo(w[0], 0.5 * lengths[w[0]])
        edge1, pos1 = mapper.to_sumo(w[-1], 0.5 * lengths[w[-1]])
        assert r.edges[0] == edge0 and abs((r.depart_pos or 0.0) - pos0) < 1.0
        assert r.edges[-1] == edge1 and abs((r.arrival_pos or net.getEdge(edge1).getLength()) - pos1) < 1.0
        assert driven_segments(mapper, r) == w
        return
    pytest.skip("no walk with long end segments on the Helsinki net")
