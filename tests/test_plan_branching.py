"""Hour-dependent branch probabilities of the policy's trie (:mod:`pipeline.plan.branching`)."""

from __future__ import annotations

import numpy as np

from pipeline.plan.branching import hourly_prob
from pipeline.plan.knowledge import PlanKnowledge
from pipeline.plan.policy import Trie, build_policy

#: Mornings (7 h UTC) the driver goes a -> b -> c (a crowded street), evenings (18 h) a -> b -> d.
ROUTES = [("r1", ("a", "b", "c"), 5.0), ("r2", ("a", "b", "d"), 5.0), ("r3", ("a", "e"), 2.0)]
HOURS = {("a", "b", "c"): np.eye(24)[7] * 5, ("a", "b", "d"): np.eye(24)[18] * 5}  # r3: no hours known


def knowledge() -> PlanKnowledge:
    segs = ["a", "b", "c", "d", "e"]
    dens = {s: np.full(24, 1000.0 if s == "c" else 10.0) for s in segs}
    e = {s: 0.05 for s in segs}
    return PlanKnowledge(routes=ROUTES, e_mean=e, e_max=dict(e), density=dens, trip_routes=ROUTES, trip_hours=HOURS)


def test_hourly_probabilities_follow_the_trips_hours_and_shrink_to_all_day():
    trie = Trie.of(ROUTES)
    all_day = trie.prob()
    wide = hourly_prob(trie, ROUTES, HOURS, kernel_h=1e6, prior=0.0)  # every hour alike
    assert np.allclose(wide, all_day[None, :], atol=1e-9)
    sharp = hourly_prob(trie, ROUTES, HOURS, kernel_h=1.0, prior=0.0)
    c, d = trie.walk(["a", "b", "c"]), trie.walk(["a", "b", "d"])
    assert sharp[7, c] > 0.99 and sharp[7, d] < 0.01 and sharp[18, d] > 0.99
    # a prior of pseudo-trips pulls an hour towards the all-day split, strictly in between
    mid = hourly_prob(trie, ROUTES, HOURS, kernel_h=1.0, prior=4.0)
    assert all_day[c] < mid[7, c] < sharp[7, c]
    # the children of a node never hold more than its probability mass (the rest: trips ending)
    par = np.asarray(trie.parent)
    for h in range(24):
        for node in range(-1, len(trie.seg)):
            assert mid[h, par == node].sum() <= 1.0 + 1e-12


def test_the_morning_policy_keeps_energy_for_the_crowded_street_the_evening_one_does_not():
    k = knowledge()
    hourly = build_policy(k, hour_kernel_h=1.0, hour_prior=0.0, margin_kwh=0.0)
    flat = build_policy(k, hour_kernel_h=None, margin_kwh=0.0)
    a = hourly.trie.walk(["a"])
    # at 7 h c follows b for sure: the first 0.05 kWh are kept for c (threshold = c's cost);
    # at 18 h d (no more crowded than a) follows: nothing is worth keeping energy for
    assert abs(hourly.a_exact[a, 7] - 0.05) < 1e-6
    assert hourly.a_exact[a, 18] < 1e-9
    # all day, half of the trips reach c: 0.5 x 1000 > 10 persons per kWh, so every hour keeps it
    assert np.allclose(flat.a_exact[flat.trie.walk(["a"])], 0.05, atol=1e-6)
    assert hourly.params["hour_kernel_h"] == 1.0 and flat.params["hour_kernel_h"] is None


def test_trip_hours_count_whole_trips_by_utc_departure_hour():
    import pandas as pd

    from pipeline.constructs.route import DrivenTrip
    from pipeline.plan.knowledge import trip_route_hours

    t7, t18 = pd.Timestamp("2026-02-16 08:05", tz="Europe/Paris"), pd.Timestamp("2026-02-16 18:40", tz="UTC")
    pieces = [DrivenTrip("v", "t1", 0, ["a", "b"], t7, t7), DrivenTrip("v", "t1", 1, ["b", "c"], t7, t7),
              DrivenTrip("v", "t2", 0, ["a", "b", "c"], t18, t18), DrivenTrip("v", "t3", 0, ["a"], t18, t18)]
    got = trip_route_hours(pieces)
    assert set(got) == {("a", "b", "c"), ("a",)}
    assert got[("a", "b", "c")][7] == 1 and got[("a", "b", "c")][18] == 1 and got[("a", "b", "c")].sum() == 2
    assert got[("a",)][18] == 1 and got[("a",)].sum() == 1


#: Trips that started one segment earlier (at h) drive the same a -> b as the others: the trie
#: keeps them in two subtrees; b's branch counts differ between the two.
POOL = [("r1", ("h", "a", "b", "c"), 3.0), ("r2", ("a", "b", "d"), 3.0), ("r3", ("h", "a", "b", "d"), 1.0),
        ("r4", ("a", "b", "c"), 1.0), ("r5", ("a", "b", "e"), 2.0), ("r6", ("h", "a", "b"), 2.0)]


def test_pooled_branching_counts_every_node_with_the_same_last_segments():
    from pipeline.plan.branching import pooled

    trie = Trie.of(POOL)
    own, _ = pooled(trie, trie.count, None)
    assert np.allclose(own, trie.prob())
    hab, ab = trie.walk(["h", "a", "b"]), trie.walk(["a", "b"])
    assert abs(own[trie.walk(["h", "a", "b", "c"])] - 3 / 6) < 1e-12  # its own counts: 3 of 6 trips
    p, seen = pooled(trie, trie.count, 2)
    # the group {h-a-b, a-b}: 12 trips, c 4, d 4, e 2, 2 ending at b
    for path, want in {("h", "a", "b", "c"): 4 / 10, ("h", "a", "b", "d"): 4 / 10,
                       ("a", "b", "c"): 4 / 12, ("a", "b", "d"): 4 / 12, ("a", "b", "e"): 2 / 12}.items():
        assert abs(p[trie.walk(list(path))] - want) < 1e-12, path
    # h-a-b has no child e: e's pooled share stays out (renormalised over c, d and ending there)
    par = np.asarray(trie.parent)
    assert abs(1.0 - p[par == hab].sum() - 2 / 10) < 1e-12 and abs(1.0 - p[par == ab].sum() - 2 / 12) < 1e-12
    assert seen[trie.walk(["a", "b", "c"])] == 12.0
    # nodes with shorter paths than k keep their own counts (the roots' children: shares of all trips)
    assert np.allclose(p[par < 0], own[par < 0])
    # per hour with the counts spread evenly and no prior, the same as all day
    hourly = hourly_prob(trie, POOL, {}, kernel_h=2.0, prior=0.0, context_k=2)
    assert np.allclose(hourly, p[None, :], atol=1e-12)


def test_pooled_branching_keeps_the_policy_exact_and_safe():
    """With pooled probabilities the trie is still a scenario tree (children sum to at most 1),
    so the exact DP and its budget safety hold; pooled and own counts give other thresholds."""
    segs = ["h", "a", "b", "c", "d", "e"]
    # at h-a-b, c is worth keeping energy for when P(c) x 22 > 10 (d and e are worth nothing):
    # with its own counts (P = 1/2) it is, pooled (P = 0.4) it is not
    dens = {s: np.full(24, {"c": 22.0, "d": 0.0, "e": 0.0}.get(s, 10.0)) for s in segs}
    e = {s: 0.05 for s in segs}
    k = PlanKnowledge(routes=POOL, e_mean=e, e_max=dict(e), density=dens, trip_routes=POOL, trip_hours={})
    own = build_policy(k, hour_kernel_h=None, margin_kwh=0.0, context_k=None)
    pool = build_policy(k, hour_kernel_h=None, margin_kwh=0.0, context_k=2)
    assert pool.params["context_k"] == 2 and own.params["context_k"] is None
    assert np.all(pool.a_exact >= 0)
    n = pool.trie.walk(["h", "a", "b"])
    assert np.allclose(own.a_exact[n], 0.05, atol=1e-9) and np.allclose(pool.a_exact[n], 0.0, atol=1e-9)
