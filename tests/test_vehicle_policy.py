"""The exported adaptive policy as the car reads it: the car's x equals the planner's over trie
nodes, hours and energies; off the stored routes the Markov fallback answers; the old ``x()``
API and ``kerb vehicle lookup --prefix``."""

from __future__ import annotations

import json

import numpy as np
import pytest


TRANSITIONS = [("s1", "s2", 8), ("s2", "s3", 5), ("s2", "s5", 5), ("s3", "s4", 5), ("s4", "", 5), ("s5", "s7", 2),
               ("s5", "", 3), ("s6", "s2", 2), ("s7", "", 2), ("s8", "s2", 1), ("s8", "s6", 1), ("s9", "s8", 3),
               ("s9", "", 1)]


@pytest.fixture(scope="module")
def shipped(tmp_path_factory, fill_tables):
    from pipeline.db import connect
    from pipeline.export.stage import export_vehicle
    from pipeline.plan.vehicle_file import export_knowledge
    from pipeline.plan.knowledge import from_tables
    from pipeline.plan.policy import build_policy

    d = tmp_path_factory.mktemp("policy")
    db = d / "kerb.duckdb"
    con = connect(db)
    fill_tables(con)
    con.executemany("INSERT INTO transitions (vehicle_id, context, from_segment_id, to_segment_id, count) "
                    "VALUES ('v1', [], ?, ?, ?)", TRANSITIONS)
    con.execute("INSERT INTO segment_energy VALUES ('v1', 's8', 3, 0.0, 0.0, NULL, NULL, 'test')")
    con.executemany("INSERT INTO pedestrian_density VALUES (?, ?, ?, 'test')",
                    [(s, h, 50.0 + h) for s in ("s8", "s9") for h in range(24)])
    know = from_tables(con, "v1")
    pol = build_policy(know)
    from pipeline.keys import init_keys

    keys = init_keys(d / "keys")  # the car's lookup verifies the signature (h-14)
    info = export_vehicle(con, "v1", d / "v1.kerb", key=keys["private_key"])
    info["public_key"] = keys["public_key"]
    same = export_knowledge(con, know, d / "again.kerb")
    con.close()
    return db, info, pol, know, same


def _planner_x(pol, a_code, c, E):
    """The planner's x from its own (quantised) numbers."""
    if a_code == 65535:
        return 0.0
    return min(max((E - a_code * pol.quantum_kwh) / c, 0.0), 1.0) if E > 0 else 0.0


def test_car_x_equals_planner_over_nodes_hours_energies(shipped):
    from pipeline.vehicle import VehicleSchedule

    _, info, pol, _, same = shipped
    car = VehicleSchedule.load(info["path"])
    assert car.kind == "trie_policy" and car.header["kind"] == "trie_policy"
    assert info["payload_sha256"] == same["payload_sha256"]  # export and validation write the same file
    energies = np.concatenate([[-0.01, 0.0], np.linspace(0.0005, 0.25, 40)])
    trie, checked = pol.trie, 0
    for n in range(len(trie.seg)):
        path, j = [], n
        while j >= 0:
            path.append(trie.seg[j])
            j = trie.parent[j]
        path = path[::-1]
        for h in range(24):
            for E in energies:
                d = car.decision(path[-1], float(E), h, path)
                assert d.source == "route"
                want = _planner_x(pol, int(pol.a_code[n, h]), float(pol.cost[n]), float(E))
                assert d.x == want
                # within the quantum of the exact DP threshold, and never above it (rounded up)
                exact = min(max((E - pol.a_exact[n, h]) / pol.cost[n], 0.0), 1.0) if E > 0 else 0.0
                assert exact - pol.quantum_kwh / pol.cost[n] - 1e-12 <= d.x <= exact + 1e-12
                assert d.x * d.cost_kwh <= max(E, 0.0) + 1e-15
                checked += 1
    assert checked == len(trie.seg) * 24 * len(energies)


def _node(pol, path):
    return pol.trie.walk(path)


def test_off_the_stored_routes_reanchor_then_the_markov_fallback(shipped):
    from pipeline.vehicle import VehicleSchedule

    _, info, pol, know, _ = shipped
    car = VehicleSchedule.load(info["path"])
    # only the segments no stored route passes need a fallback (elsewhere the car re-anchors)
    assert pol.fb_segments == ["s8", "s9"]
    # left the stored route (or started mid-route): the node of the segment agreeing with the
    # longest tail of the prefix, the most driven one on a tie
    anchors = {("s8", "s2"): ["s1", "s2"], ("s1", "s3"): ["s1", "s2", "s3"],
               ("s6", "s2", "s3"): ["s1", "s2", "s3"], ("s6", "s2", "s3", "s4"): ["s1", "s2", "s3", "s4"],
               ("s9", "s5", "s7"): ["s6", "s2", "s5", "s7"]}
    for h in (0, 9, 17):
        for E in (0.0, 0.01, 0.05, 0.2):
            for prefix, path in anchors.items():
                d = car.decision(prefix[-1], E, h, list(prefix))
                n = _node(pol, path)
                assert d.source == "route", prefix
                assert d.x == _planner_x(pol, int(pol.a_code[n, h]), float(pol.cost[n]), E)
            # s8 is on no stored route (driven once, s8 -> s2): the Markov fallback answers
            for prefix in (["s8"], ["s1", "s8"]):
                d = car.decision("s8", E, h, prefix)
                assert d.source == "markov", prefix
                j = pol.fb_segments.index("s8")
                assert d.x == _planner_x(pol, int(pol.fb_code[j, h]), float(pol.fb_cost[j]), E)
                assert d.x * d.cost_kwh <= E + 1e-15
    # the fallback threshold is the Bellman DP's on the chain unrolled (here acyclic, so the
    # unrolled tree is finite): the same as the exact trie DP on that tree, within the grid step
    from pipeline.plan.bellman import solve_tree
    from pipeline.plan.policy import FLOOR_SHARE, MARGIN_KWH, MARKOV_GRID, MARKOV_TOP_KWH, segment_costs

    succ = {}
    for a_, b_, n_ in TRANSITIONS:
        succ.setdefault(a_, {})[b_] = succ.get(a_, {}).get(b_, 0) + n_
    parent, prob, segs = [], [], []

    def unroll(s, up, p):
        k = len(segs)
        parent.append(up)
        prob.append(p)
        segs.append(s)
        tot = sum(succ[s].values())
        for t, n_ in succ[s].items():
            if t:
                unroll(t, k, n_ / tot)

    unroll("s9", -1, 1.0)
    cost, _ = segment_costs(know, segs)
    cost = np.asarray(cost, dtype=np.float32).astype(float)
    step = MARKOV_TOP_KWH / (MARKOV_GRID - 1)
    for h in (0, 9, 17):
        a_tree, _ = solve_tree(parent, prob, cost, know.d(segs, h) * know.energy(segs))
        j = pol.fb_segments.index("s9")
        assert a_tree[0] > 2 * step  # something ahead worth keeping energy for
        assert abs(pol.fb_exact[j, h] - (max(a_tree[0], FLOOR_SHARE * know.reserve("s9")) + MARGIN_KWH)) <= 2 * step + 1e-9
    assert car.decision("zz", 0.1, 9, ["s1", "zz"]) == (0.0, "unknown", None, None)


def test_the_file_carries_the_execution_rule(shipped, tmp_path):
    from pipeline.db import connect
    from pipeline.errors import KerbError
    from pipeline.plan.vehicle_file import export_knowledge
    from pipeline.vehicle import EV_MIN_SPEED_MS, VehicleSchedule, electric_now

    db, info, _, know, _ = shipped
    car = VehicleSchedule.load(info["path"])
    assert car.ev_min_speed_ms == EV_MIN_SPEED_MS > 0 and car.header["execution"]["ev_min_speed_ms"] == EV_MIN_SPEED_MS
    assert electric_now(True, 5.0, car.ev_min_speed_ms) and not electric_now(True, 0.0, car.ev_min_speed_ms)
    assert electric_now(True, None, car.ev_min_speed_ms) and not electric_now(False, 5.0, car.ev_min_speed_ms)
    con = connect(db, read_only=True)
    try:
        export_knowledge(con, know, tmp_path / "none.kerb", ev_min_speed_ms=0.0)
        assert VehicleSchedule.load(tmp_path / "none.kerb").ev_min_speed_ms == 0.0  # no rule: electric at any speed
        with pytest.raises(KerbError, match="ev_min_speed_ms"):
            export_knowledge(con, know, tmp_path / "bad.kerb", ev_min_speed_ms=-1.0)
    finally:
        con.close()


def test_old_x_api_is_the_prefix_of_one(shipped):
    from pipeline.vehicle import ScheduleFileError, VehicleSchedule

    _, info, _, _, _ = shipped
    car = VehicleSchedule.load(info["path"])
    for s in ("s1", "s2", "s6", "s8"):
        for E in (0.0, 0.02, 0.3):
            assert car.x(s, E, 9) == car.decide(s, E, 9, [s]) == car.decide(s, E, 9)
    with pytest.raises(ScheduleFileError, match="zz"):
        car.x("zz", 0.1, 9)
    with pytest.raises(ScheduleFileError, match="hour"):
        car.x("s1", 0.1, 24)
    with pytest.raises(ScheduleFileError, match="prefix"):
        car.decide("s2", 0.1, 9, ["s1"])


def test_lookup_cli_with_prefix(shipped, kerb):
    from pipeline.vehicle import VehicleSchedule

    _, info, _, _, _ = shipped
    car = VehicleSchedule.load(info["path"])
    base = ("vehicle", "lookup", info["path"], "--public-key", info["public_key"], "--remaining-kwh", "0.08",
            "--hour", "9")
    cp = kerb(*base, "--segment", "s5", "--prefix", "s1,s2,s5", "--json")
    assert cp.returncode == 0, cp.stderr
    r = json.loads(cp.stdout)
    assert r["source"] == "route" and r["prefix"] == ["s1", "s2", "s5"] and r["kind"] == "trie_policy"
    assert r["x"] == car.decide("s5", 0.08, 9, ["s1", "s2", "s5"])
    cp = kerb(*base, "--segment", "s8", "--prefix", "s1,s8", "--json")
    assert cp.returncode == 0 and json.loads(cp.stdout)["source"] == "markov"
    cp = kerb(*base, "--segment", "s5", "--prefix", "s1,s2")
    assert cp.returncode == 2 and "--prefix" in cp.stderr and "Traceback" not in cp.stderr
    assert len(cp.stderr.strip().splitlines()) == 1
    cp = kerb(*base, "--segment", "s2", "--json")  # no prefix: the old contract
    assert cp.returncode == 0 and json.loads(cp.stdout)["x"] == car.x("s2", 0.08, 9)


def test_trip_cursor_equals_the_whole_prefix(shipped):
    from pipeline.vehicle import VehicleSchedule

    _, info, _, _, _ = shipped
    car = VehicleSchedule.load(info["path"])
    for drive in (["s1", "s2", "s3", "s4"], ["s6", "s2", "s5", "s7"], ["s1", "s2", "s2", "s5", "s7"],
                  ["s8", "s2", "s5"], ["s1", "s3", "s4"], ["zz", "s2"], ["s6", "s2", "s3", "s4"], ["s8", "s8", "s1"]):
        trip, seen = car.trip(), []
        for k, s in enumerate(drive):
            if not seen or seen[-1] != s:
                seen.append(s)
            E = 0.12 - 0.02 * k
            assert trip.enter(s, E, 9) == car.decision(s, E, 9, seen), (drive, k)
        assert trip.prefix == seen


def test_hours_on_two_processes_plan_the_same(shipped):
    from pipeline.plan.policy import build_policy

    _, _, pol, know, _ = shipped
    two = build_policy(know, workers=2)
    assert np.array_equal(two.a_exact, pol.a_exact) and np.array_equal(two.a_code, pol.a_code)


def test_a_segment_on_no_stored_route_keeps_the_trip_node(shipped):
    """A connector the matcher left out between two pieces of a trip (no stored route passes it)
    is answered as unknown, and the trip goes on from the node it had reached: s6 → zz → s2 → s5
    is the stored s6 → s2 → s5 (re-anchoring s2 on its one-segment tail would pick the more
    driven s1 → s2 and then s1 → s2 → s5, another node with other thresholds)."""
    from pipeline.vehicle import VehicleSchedule

    _, info, pol, _, _ = shipped
    car = VehicleSchedule.load(info["path"])
    drive = ["s6", "zz", "s2", "s5"]
    n = _node(pol, ["s6", "s2", "s5"])
    assert n != _node(pol, ["s1", "s2", "s5"])
    other = _node(pol, ["s1", "s2", "s5"])
    differ = 0
    for h in (0, 9, 17):
        for E in np.linspace(0.0, 0.3, 31):
            trip = car.trip()
            for k, s in enumerate(drive):
                d = trip.enter(s, float(E), h)
                assert d == car.decision(s, float(E), h, drive[:k + 1])
                assert d.source == ("unknown" if s == "zz" else "route")
            assert d.x == _planner_x(pol, int(pol.a_code[n, h]), float(pol.cost[n]), float(E))
            differ += d.x != _planner_x(pol, int(pol.a_code[other, h]), float(pol.cost[other]), float(E))
    assert differ > 0  # the two nodes' answers differ somewhere, so the test tells them apart


def test_the_trie_holds_whole_trips():
    """Pieces of one trip are one route of the policy's trie (the car's prefix runs across the
    matcher's gap), while the route store keeps them apart."""
    from pipeline.constructs.route import DrivenTrip
    from pipeline.plan.knowledge import trip_routes, whole_trips

    pieces = [DrivenTrip("v", "t1", 0, ["a", "b"], None, None), DrivenTrip("v", "t1", 1, ["b", "c", "d"], None, None),
              DrivenTrip("v", "t2", 0, ["a", "b"], None, None)]
    assert [(t.trip_id, t.segments) for t in whole_trips(pieces)] == [("t1", ["a", "b", "c", "d"]), ("t2", ["a", "b"])]
    assert sorted((s, c) for _, s, c in trip_routes(pieces)) == [(("a", "b"), 1.0), (("a", "b", "c", "d"), 1.0)]


def test_one_unreported_segment_keeps_the_trip_on_its_branch(shipped):
    """A segment the car did not report between two stored ones (a connector too short for its
    matcher, or merged into a junction by the replay's network): s6 → s5 continues the trip's
    own s6 → s2 → s5, where the one-segment tail would re-anchor on the more driven s1 → s2 → s5."""
    from pipeline.vehicle import VehicleSchedule

    _, info, pol, _, _ = shipped
    car = VehicleSchedule.load(info["path"])
    own, other = _node(pol, ["s6", "s2", "s5"]), _node(pol, ["s1", "s2", "s5"])
    assert own != other
    differ = 0
    for h in (0, 9, 17):
        for E in np.linspace(0.0, 0.3, 31):
            trip = car.trip()
            trip.enter("s6", float(E), h)
            d = trip.enter("s5", float(E), h)
            assert d == car.decision("s5", float(E), h, ["s6", "s5"])
            assert d.source == "route"
            assert d.x == _planner_x(pol, int(pol.a_code[own, h]), float(pol.cost[own]), float(E))
            differ += d.x != _planner_x(pol, int(pol.a_code[other, h]), float(pol.cost[other]), float(E))
    assert differ > 0
    # two unreported segments are no skip: the car re-anchors on the tail as before (no node of
    # s7 has s6 before it: the most driven node of s7)
    d = car.decision("s7", 0.2, 9, ["s6", "s7"])
    n = max((m for m in range(len(pol.trie.seg)) if pol.trie.seg[m] == "s7"), key=lambda m: (pol.trie.count[m], -m))
    assert d.x == _planner_x(pol, int(pol.a_code[n, 9]), float(pol.cost[n]), 0.2)


def test_the_header_says_how_the_floor_and_the_branching_were_made(shipped):
    """The file's execution rule (petrol below ev_min_speed_ms) decides whether the threshold
    floor keeps a stop's electric idling; the header carries it and the branch pooling."""
    from pipeline.plan.policy import CONTEXT_K
    from pipeline.vehicle import VehicleSchedule

    _, info, _, _, _ = shipped
    car = VehicleSchedule.load(info["path"])
    assert car.header["execution"]["ev_min_speed_ms"] > 0
    assert car.header["policy"]["floor_wait"] is False
    assert car.header["policy"]["context_k"] == CONTEXT_K
