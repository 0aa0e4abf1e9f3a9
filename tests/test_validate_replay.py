"""The validation replay is fair and deterministic (issue #13): every run of a trip starts from
the same saved SUMO state (walkers, signals, clock), so all strategies of a trip drive the same
trajectory and meet the same walkers, the same strategy run twice gives the same figures, and a
trip's runs do not depend on the trips replayed before it. Real Helsinki net, libsumo."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.validate.replay import HeldOutTrip, replay_runs
from pipeline.validate.pieces import FractionIndex

RUNS = {"ev": 1.0, "petrol": 0.0, "half": 0.5, "ev_again": 1.0, "odd_steps": 0.0}
#: The run driven step by step: electric on the steps ending at an odd second of its clock.
ODD = {float(k) for k in range(1, 4000, 2)}


def _trips(con, net, k: int = 2) -> list[HeldOutTrip]:
    """``k`` routes of >= 8 segments between far-apart edges, as held-out trips: their segments,
    driven from 40 % into the first to 60 % into the last (as a matched trip whose end segments
    were partly driven), on the route :func:`route_for_segments` builds for them."""
    import sumolib

    from pipeline.network.sumo_route import route_for_segments

    n = sumolib.net.readNet(str(net))
    m = con.execute("SELECT sumo_edge_id, segment_id, edge_start_m FROM segment_sumo "
                    "WHERE edge_start_m IS NOT NULL ORDER BY sumo_edge_id, edge_start_m").fetchall()
    on: dict[str, list[str]] = {}
    for e, s, _ in m:
        on.setdefault(e, []).append(s)
    edges = sorted(on)
    rng = np.random.default_rng(5)
    out = []
    for _ in range(400):
        a, b = rng.choice(len(edges), 2, replace=False)
        path, _ = n.getShortestPath(n.getEdge(edges[a]), n.getEdge(edges[b]), vClass="passenger")
        if not path:
            continue
        route = [e.getID() for e in path]
        segs = [s for e in route for s in on.get(e, [])]
        segs = [s for i, s in enumerate(segs) if i == 0 or s != segs[i - 1]]
        # start at a segment whose first edge also holds the segment before it (a trip that
        # starts inside an edge: the replay must not drive that edge's earlier segments)
        first = {s: next(e for e in route if s in on.get(e, [])) for s in segs}
        i = next((i for i in range(1, len(segs) - 8) if segs[i - 1] in on[first[segs[i]]]), None)
        if i is not None and len(route) >= 5:
            segs = segs[i:]
            r = route_for_segments(con, segs, 0.6, 0.6, net=n)
            out.append(HeldOutTrip(f"t{len(out)}", segs, r.edges, 12, depart_pos=r.depart_pos,
                                   arrival_pos=r.arrival_pos, route=r))
            if len(out) == k:
                return out
    pytest.skip("no route of 8 segments found on the Helsinki net")


def _replay(db, trips, tmp_path, tag):
    from pipeline.db import connect
    from pipeline.network import sumo_net_path

    con = connect(db, read_only=True)
    try:
        net = sumo_net_path(con)
        index = FractionIndex.from_db(con)
    finally:
        con.close()
    runs, persons, facts = replay_runs(
        net, trips, list(RUNS), index, lambda name, trip, seg, prefix, left: RUNS[name],
        budget_kwh=10.0, seed=3, work_dir=tmp_path / tag, density_of=lambda s, h: 3000.0,
        walker_weight=lambda e, h: 1.0, walker_cap=60,
        schedule=lambda name, trip: ODD if name == "odd_steps" else None)
    return {(r.trip_id, r.strategy): r for r in runs}, persons, facts


@pytest.fixture(scope="module")
def replayed(helsinki_network, tmp_path_factory):
    from pipeline.db import connect
    from pipeline.network import sumo_net_path

    tmp = tmp_path_factory.mktemp("replay")
    con = connect(helsinki_network, read_only=True)
    try:
        trips = _trips(con, sumo_net_path(con))
    finally:
        con.close()
    both = _replay(helsinki_network, trips, tmp, "both")
    alone = _replay(helsinki_network, trips[1:], tmp, "alone")
    return trips, both, alone


def _entries(run) -> list[tuple[str, float]]:
    """(edge, time) at every edge the car enters."""
    st = run.steps
    new = st["edge"] != st["edge"].shift()
    return list(zip(st.loc[new, "edge"], st.loc[new, "t"]))


def test_every_strategy_of_a_trip_drives_the_same_trajectory(replayed):
    trips, (runs, _, facts), _ = replayed
    for trip in trips:
        ev = runs[(trip.trip_id, "ev")]
        assert ev.arrived and not ev.error and len(ev.steps) > 20
        for name in RUNS:
            r = runs[(trip.trip_id, name)]
            assert _entries(r) == _entries(ev), (trip.trip_id, name)
            for c in ("t", "lane_pos", "speed_ms"):  # t: the run's own clock
                assert np.array_equal(r.steps[c].to_numpy(), ev.steps[c].to_numpy()), (trip.trip_id, name, c)
            # the same walkers, met at the same steps
            assert np.array_equal(r.steps["persons_present"].to_numpy(), ev.steps["persons_present"].to_numpy())
    assert facts["walkers_added"] > 0


def test_the_replay_drives_the_trips_own_segments(replayed, helsinki_network):
    """The segments the car enters (the controller's decisions, in order) are the trip's own,
    from its first to its last, nothing before, after or in between that the trip did not drive
    (slivers under a metre of lane on netconvert's junction stubs aside)."""
    from pipeline.db import connect
    from pipeline.network import SumoPositionMapper

    con = connect(helsinki_network, read_only=True)
    try:
        mapper = SumoPositionMapper(con)
    finally:
        con.close()
    trips, (runs, _, _), _ = replayed

    def real(seg):
        return any(e1 - e0 >= 1.0 for _, _, _, e0, e1 in mapper._by_segment.get(seg, []))

    from pipeline.network.sumo_route import segments_on_route

    for trip in trips:  # the first edge holds a segment before the trip's first one
        assert segments_on_route(mapper, trip.edges)[0] != trip.segments[0]
        assert trip.depart_pos is not None and trip.arrival_pos is not None
        want = [s for s in trip.segments if real(s) and s not in trip.route.unmapped]
        for name in ("ev", "half"):
            got = [d["segment_id"] for d in runs[(trip.trip_id, name)].decisions]
            assert [s for s in got if real(s)] == want, (trip.trip_id, name)
        st = runs[(trip.trip_id, "ev")].steps
        assert st["lane_pos"].iloc[0] >= trip.depart_pos - 0.01  # it departs inside its first segment (cm)


def test_modes_differ_only_in_energy_and_exhaust(replayed):
    trips, (runs, _, _), _ = replayed
    for trip in trips:
        ev, pe, half = (runs[(trip.trip_id, k)] for k in ("ev", "petrol", "half"))
        assert ev.steps["nox_mg"].sum() == 0 and ev.steps["elec_wh"].sum() > 0
        assert pe.steps["elec_wh"].abs().sum() == 0 and pe.steps["nox_mg"].sum() > 0
        assert 0 < half.steps["elec_wh"].sum() < ev.steps["elec_wh"].sum()
        assert 0 < half.steps["nox_mg"].sum() < pe.steps["nox_mg"].sum()


def test_the_same_strategy_twice_gives_identical_figures(replayed):
    trips, (runs, _, _), _ = replayed
    for trip in trips:
        a, b = runs[(trip.trip_id, "ev")].steps, runs[(trip.trip_id, "ev_again")].steps
        cols = ["t", "edge", "segment_id", "speed_ms", "elec_wh", "nox_mg", "co2_mg", "persons_present"]
        assert a[cols].equals(b[cols])


def test_the_car_meets_walkers_and_counts_only_its_own_run(replayed):
    trips, (runs, persons, _), (alone, _, _) = replayed
    met = {t.trip_id: runs[(t.trip_id, "ev")].steps["persons_present"].sum() for t in trips}
    assert max(met.values()) > 0
    # per-run counts: one row per step of every run, keyed by (trip, strategy)
    assert len(persons) == sum(len(r.steps) for r in runs.values())
    assert set(zip(persons["trip_id"], persons["strategy"])) == set(runs)
    # a trip replayed alone is replayed exactly as after another trip (no walker, clock or
    # random draw of the earlier trip reaches it)
    t1 = trips[1].trip_id
    for name in RUNS:
        x, y = runs[(t1, name)].steps, alone[(t1, name)].steps
        assert x[["t", "edge", "speed_ms", "elec_wh", "nox_mg", "persons_present"]].equals(
            y[["t", "edge", "speed_ms", "elec_wh", "nox_mg", "persons_present"]]), name


def test_a_run_driven_step_by_step_follows_its_schedule_from_the_first_step(replayed):
    """The hindsight bound's replay drives a given set of steps electric (the run clock ``t`` of
    each step's end), the first step after departure included."""
    trips, (runs, _, _), _ = replayed
    for trip in trips:
        st = runs[(trip.trip_id, "odd_steps")].steps
        assert len(st) > 20 and (st["ev"].to_numpy() == np.isin(st["t"].to_numpy(), list(ODD))).all()
        ev = st["ev"].to_numpy()
        assert (st.loc[ev, "nox_mg"] == 0).all() and (st.loc[~ev, "elec_wh"] == 0).all()
