"""Mining: the route store, the paper's route probabilities, the Markov model, kerb mine/predict."""

from __future__ import annotations

import json
from datetime import datetime, timedelta, timezone
from fractions import Fraction

import pytest

from pipeline.db import connect
from pipeline.mine.markov import MarkovModel, count_transitions, load_markov, storage_bytes
from pipeline.mine.probability import END, next_segment_probabilities, route_probabilities, segment_probabilities
from pipeline.mine.routes import RouteStore, canonical_sequence, route_id_of

PAPER = [("R1", ["r1", "r2", "r3"], 100), ("R2", ["r1", "r2", "r4"], 200), ("R3", ["r1", "r5", "r4"], 400)]
PAPER_P = {"r1": Fraction(1), "r2": Fraction(3, 7), "r3": Fraction(1, 7), "r4": Fraction(6, 7), "r5": Fraction(4, 7)}
T0 = datetime(2026, 1, 5, 8, 0, tzinfo=timezone.utc)


def insert_trips(con, vehicle, trips, start=T0, fractions=None, tag="t"):
    """matched_segments rows: each trip a list of segments, 10 s per segment, one trip per hour."""
    rows = []
    for k, segs in enumerate(trips):
        t = start + timedelta(hours=k)
        fr = (fractions or {}).get(k, [1.0] * len(segs))
        for i, s in enumerate(segs):
            rows.append((vehicle, f"{tag}{k:05d}", i, s, t + timedelta(seconds=10 * i),
                         t + timedelta(seconds=10 * i + 10), 0, fr[i], 10))
    con.executemany("INSERT INTO matched_segments VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)", rows)


def paper_trips():
    # Interleaved, so the store's arrival order is not simply route by route.
    trips = []
    for k in range(400):
        trips.append(["r1", "r5", "r4"])
        if k < 200:
            trips.append(["r1", "r2", "r4"])
        if k < 100:
            trips.append(["r1", "r2", "r3"])
    return trips


def test_paper_worked_example_exact():
    assert segment_probabilities(PAPER, "r1", exact=True) == PAPER_P
    assert route_probabilities(PAPER, "r1") == pytest.approx({"R1": 1 / 7, "R2": 2 / 7, "R3": 4 / 7})
    assert next_segment_probabilities(PAPER, "r1") == pytest.approx({"r2": 3 / 7, "r5": 4 / 7})
    # On r2 only routes 1 and 2 remain; segments behind the car do not count.
    assert segment_probabilities(PAPER, "r2", exact=True) == {"r2": 1, "r3": Fraction(1, 3), "r4": Fraction(2, 3)}
    assert next_segment_probabilities(PAPER, "r3") == {END: 1.0}
    assert segment_probabilities(PAPER, "r4", prefix=["r5", "r4"], exact=True) == {"r4": 1}
    assert segment_probabilities(PAPER, "r9") == {}


def test_markov_matches_paper_example_for_every_order():
    seqs = [s for _, s, c in PAPER for _ in range(c)]
    for k in (1, 2, 3):
        m = MarkovModel(count_transitions(seqs, k), k)
        p = m.visit_probabilities("r1")
        assert p == pytest.approx({s: float(v) for s, v in PAPER_P.items()}, abs=1e-12)
    # Order 2 conditions on the segment before: after r5, r4 always ends the trip.
    m2 = MarkovModel(count_transitions(seqs, 2), 2)
    assert m2.next_distribution(["r5", "r4"]) == {END: 1.0}


def test_markov_hitting_probabilities_with_a_loop():
    # a -> b -> c -> b -> d (3x) and a -> d (1x): b and c lie on a cycle.
    m = MarkovModel(count_transitions([["a", "b", "c", "b", "d"]] * 3 + [["a", "d"]], 1))
    p = m.visit_probabilities("a")
    # P(b) = 3/4; from b: c w.p. 1/2 (else d), c always returns to b -> P(c) = 3/4 * 1/2.
    assert p == pytest.approx({"a": 1.0, "b": 0.75, "c": 0.375, "d": 1.0})
    assert all(0.0 <= v <= 1.0 for v in p.values())


def test_markov_backoff_to_lower_order():
    m = MarkovModel(count_transitions([["x", "a", "b"], ["y", "a", "c"]], 2), 2)
    assert m.next_distribution(["x", "a"]) == {"b": 1.0}
    # Context (z,) never seen before a: back off to order 1.
    assert m.next_distribution(["z", "a"]) == {"b": 0.5, "c": 0.5}
    assert m.next_distribution(["nowhere"]) is None
    assert m.visit_probabilities("nowhere") == {}


def test_canonical_sequence_trims_partial_ends():
    assert canonical_sequence(["a", "b", "c", "d"], [0.2, 1.0, 1.0, 0.4]) == ["b", "c"]
    assert canonical_sequence(["a", "b", "b", "c"], [0.9, 1.0, 1.0, 0.6]) == ["a", "b", "c"]
    assert canonical_sequence(["a"], [0.1]) == ["a"]


def test_route_store_capacity_replaces_rarest_then_oldest():
    st = RouteStore(capacity=3)
    day = lambda d: T0 + timedelta(days=d)  # noqa: E731
    st.add(["a", "b"], day(0))
    st.add(["a", "b"], day(1))
    st.add(["a", "c"], day(2))
    st.add(["a", "d"], day(3))
    st.add(["a", "e"], day(4))  # full: rarest are a-c and a-d (count 1); a-c is older
    keys = {r.segments for r in st.routes()}
    assert keys == {("a", "b"), ("a", "d"), ("a", "e")}
    assert st.evicted == 1
    assert st.routes()[0].count == 2 and st.routes()[0].route_id == route_id_of(["a", "b"])
    with pytest.raises(ValueError):
        RouteStore(0)


def test_kerb_predict_on_paper_routes(tmp_db, kerb):
    con = connect(tmp_db)
    con.executemany("INSERT INTO routes (vehicle_id, route_id, segments, count) VALUES ('v1', ?, ?, ?)", PAPER)
    con.close()
    cp = kerb("predict", "--vehicle", "v1", "--segment", "r1", "--json", db=tmp_db, check=True)
    p = json.loads(cp.stdout)["probabilities"]
    assert {s: Fraction(v).limit_denominator(100) for s, v in p.items()} == PAPER_P
    cp = kerb("predict", "--vehicle", "v1", "--segment", "r2", "--prefix", "r1,r2", "--json", db=tmp_db, check=True)
    assert json.loads(cp.stdout)["probabilities"] == pytest.approx({"r2": 1.0, "r4": 2 / 3, "r3": 1 / 3})
    bad = kerb("predict", "--vehicle", "nobody", "--segment", "r1", db=tmp_db)
    assert bad.returncode == 2 and "no routes mined" in bad.stderr and "Traceback" not in bad.stderr
    bad = kerb("predict", "--vehicle", "v1", "--segment", "r1", "--model", "lstm", db=tmp_db)
    assert bad.returncode == 2 and "--model" in bad.stderr


def test_kerb_mine_then_predict_both_models(tmp_db, kerb):
    con = connect(tmp_db)
    insert_trips(con, "v1", paper_trips())
    # One more trip that starts/ends on barely covered segments: it is the r1-r5-r4 route.
    insert_trips(con, "v1", [["r0", "r1", "r5", "r4", "r6"]], start=T0 + timedelta(days=60),
                 fractions={0: [0.1, 1.0, 1.0, 1.0, 0.3]}, tag="late")
    con.close()
    cp = kerb("mine", "--vehicle", "v1", "--evaluate", "--json", db=tmp_db, check=True)
    res = json.loads(cp.stdout)
    assert res["trips"] == 701 and res["routes"] == 3 and res["routes_evicted"] == 0
    last = res["evaluation"]["v1"]["rows"][-1]
    # The newest 175 trips are all r1-r5-r4, but the 526 older ones favour r2 after r1
    # (300 vs 226): r1 -> r2 is wrong, r5 -> r4 right, for both models.
    assert last["trips_seen"] == 526 and last["top1_routes"] == last["top1_markov"] == 0.5
    assert 0 < res["markov_bytes"] < res["routes_bytes"] * 10
    con = connect(tmp_db, read_only=True)
    counts = dict(con.execute("SELECT array_to_string(segments, '>'), count FROM routes WHERE vehicle_id='v1'").fetchall())
    assert counts == {"r1>r2>r3": 100, "r1>r2>r4": 200, "r1>r5>r4": 401}
    assert con.execute("SELECT status FROM runs WHERE stage='mine'").fetchall() == [("ok",)]
    m = load_markov(con, "v1")
    assert m.order == 1 and m.counts[((), "r4", END)] == 601
    con.close()
    for model in ("routes", "markov"):
        cp = kerb("predict", "--vehicle", "v1", "--segment", "r1", "--model", model, "--json", db=tmp_db, check=True)
        p = json.loads(cp.stdout)["probabilities"]
        assert p["r1"] == 1.0 and all(0 <= v <= 1 for v in p.values())
        assert p["r5"] == pytest.approx(401 / 701) and p["r4"] == pytest.approx(601 / 701)
    # Rerun: same rows, not doubled.
    kerb("mine", db=tmp_db, check=True)
    con = connect(tmp_db, read_only=True)
    assert con.execute("SELECT sum(count) FROM routes").fetchone()[0] == 701
    con.close()
    bad = kerb("mine", "--vehicle", "ghost", db=tmp_db)
    assert bad.returncode == 2 and "ghost" in bad.stderr


def test_storage_bytes_counts_ids_and_counts():
    assert storage_bytes(routes=[("R", ["ab", "c"], 5)]) == 3 + 8
    assert storage_bytes(transitions=[(["x"], "ab", "", 2)]) == 1 + 2 + 0 + 8


def test_route_prefix_backoff():
    from pipeline.mine.predict import route_model_predict

    # No route was driven r9 -> r2 -> r4, but r2 -> r4 was: back off to that tail.
    p, nxt, used = route_model_predict(PAPER, "r4", ["r9", "r2", "r4"])
    assert used == ["r2", "r4"] and p == {"r4": 1.0} and nxt == {END: 1.0}
    p, nxt, used = route_model_predict(PAPER, "r2", ["r1", "r2"])
    assert used == ["r1", "r2"] and nxt == pytest.approx({"r3": 1 / 3, "r4": 2 / 3})
    assert route_model_predict(PAPER, "r4", ["x", "r4"])[2] is None
    # Without back-off an unseen prefix leaves no route.
    assert segment_probabilities(PAPER, "r4", prefix=["r9", "r2", "r4"]) == {}


def test_markov_first_passage_ratio_equals_absorbing_solve():
    import random

    rng = random.Random(1)
    nodes = [f"n{i}" for i in range(30)]
    seqs = []
    for _ in range(300):  # random walks on a ring with jumps: cycles everywhere
        cur = rng.choice(nodes[:3])
        s = [cur]
        while rng.random() < 0.93:
            cur = nodes[(nodes.index(cur) + rng.choice([1, 2, -1, 5])) % 30]
            s.append(cur)
        seqs.append(s)
    m = MarkovModel(count_transitions(seqs, 1))
    p = m.visit_probabilities("n0")
    states, Q = m._reachable(("n0",))
    seg = [s[-1] for s in states]
    for s, v in p.items():
        if s != "n0":
            assert v == pytest.approx(MarkovModel._hitting(Q, [seg.index(s)]), abs=1e-12)
            assert 0.0 < v < 1.0
