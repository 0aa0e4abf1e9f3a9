"""The policy's planned cost and threshold floor (:mod:`pipeline.plan.policy`, :meth:`PlanKnowledge.spread`)."""

from __future__ import annotations

import numpy as np
import pandas as pd

from pipeline.mine.allowance import Allowance
from pipeline.plan.bellman import solve_tree
from pipeline.plan.knowledge import SPREAD_PRIOR_N, PlanKnowledge, spread_table
from pipeline.plan.policy import FLOOR_SHARE, build_policy, segment_costs

#: a -> b -> c (a crowded street at the end) and a -> e; b has a large realisation reserve.
ROUTES = [("r1", ("a", "b", "c"), 5.0), ("r2", ("a", "e"), 2.0)]
SEGS = ["a", "b", "c", "e"]


def knowledge(spread=None) -> PlanKnowledge:
    dens = {s: np.full(24, 1000.0 if s == "c" else 10.0) for s in SEGS}
    e = {"a": 0.04, "b": 0.05, "c": 0.03, "e": 0.06}
    allowance = Allowance(per_segment={"a": 0.002, "b": 0.08, "c": 0.001, "e": 0.003})
    return PlanKnowledge(routes=ROUTES, e_mean=e, e_max={s: 2 * v for s, v in e.items()}, density=dens,
                         allowance=allowance, trip_routes=ROUTES, e_spread=dict(spread or {}))


def test_floor_share_sets_how_much_of_the_reserve_every_threshold_keeps():
    k = knowledge()
    opts = {"hour_kernel_h": None, "margin_kwh": 0.0, "weight": "ev_energy"}
    full = build_policy(k, floor_share=1.0, **opts)
    none = build_policy(k, floor_share=0.0, **opts)
    half = build_policy(k, floor_share=0.5, **opts)
    r = np.array([k.reserve(s) for s in full.trie.seg])
    # the unfloored thresholds are the exact DP's on the trie
    trie = none.trie
    W = k.d(trie.seg, 12) * k.energy(trie.seg)
    a_dp, _ = solve_tree(trie.parent, trie.prob(), none.cost, W)
    assert np.allclose(none.a_exact[:, 12], a_dp, atol=1e-12)
    assert np.allclose(full.a_exact, np.maximum(none.a_exact, r[:, None]), atol=1e-12)
    assert np.allclose(half.a_exact, np.maximum(none.a_exact, 0.5 * r[:, None]), atol=1e-12)
    b = trie.walk(["a", "b"])
    assert none.a_exact[b, 12] < r[b] - 0.01  # the floor bites on b: 80 Wh kept back, never spent
    assert full.params["floor_share"] == 1.0 and none.params["floor_share"] == 0.0
    assert FLOOR_SHARE == 1.0  # the shipped default: a burst beyond the guard's reach stays inside the budget


def test_spread_pools_a_segments_own_sd_with_the_vehicles_typical_one():
    # cv of the segments seen >= 3 times: a 0.01/0.04 = 0.25, b 0.02/0.05 = 0.4 -> median 0.325
    spread = {"a": (10, 0.01), "b": (4, 0.02), "c": (1, 0.0)}
    k = knowledge(spread)
    sd = k.spread(SEGS)
    cv, n0 = 0.325, SPREAD_PRIOR_N
    want_a = np.sqrt((10 * 0.01 ** 2 + n0 * (cv * 0.04) ** 2) / (10 + n0))
    want_c = np.sqrt(n0 * (cv * 0.03) ** 2 / (1 + n0))  # seen once: its sd of 0 says little
    want_b = np.sqrt((4 * 0.02 ** 2 + n0 * (cv * 0.05) ** 2) / (4 + n0))
    want_e = cv * 0.06                                   # never seen electric: the typical spread
    assert np.allclose(sd, [want_a, want_b, want_c, want_e], rtol=1e-12)
    # the planned cost: ē_mean + k sd (k = 0: ē_mean as before)
    c0, _ = segment_costs(k, SEGS, cost_sd=0.0)
    c2, _ = segment_costs(k, SEGS, cost_sd=2.0)
    assert np.allclose(c0, k.energy(SEGS)) and np.allclose(c2, k.energy(SEGS) + 2 * sd)
    assert (c2 < k.energy(SEGS, "max")).all()  # between the mean and ē_max here
    # no spread mined (e.g. an old database): k sd adds nothing
    assert np.allclose(knowledge().spread(SEGS), 0.0)


def test_spread_table_reads_the_observed_rows_of_the_energy_frame():
    en = pd.DataFrame({"segment_id": ["a", "b", "m"], "mean_kwh": [0.04, 0.05, 0.02], "max_kwh": [0.08, 0.1, 0.03],
                       "n": [3, 1, 0], "std_kwh": [0.01, 0.0, np.nan]})
    assert spread_table(en) == {"a": (3, 0.01), "b": (1, 0.0)}  # model rows (n = 0) have none
    assert spread_table(en[["segment_id", "mean_kwh", "max_kwh"]]) == {}


def test_the_floor_keeps_a_stops_idling_only_for_a_car_that_idles_electric(tmp_path):
    """b has a stop in front (80 Wh: 72 Wh of electric idling, 8 Wh of head): a car that drives
    petrol while standing keeps only the head's part back on b; one that idles electric keeps it all."""
    k = knowledge()
    k.allowance = Allowance(per_segment={"a": 0.002, "b": 0.08, "c": 0.001, "e": 0.003}, default_kwh=0.075,
                            wait_kwh=0.072, stops=frozenset({"b"}))
    assert k.reserve("b", wait=False) == k.allowance.moving("b") and abs(k.reserve("b", wait=False) - 0.008) < 1e-12
    assert k.reserve("a", wait=False) == 0.002           # no stop in front: all of it is head
    assert abs(k.allowance.moving("zz") - 0.003) < 1e-12  # unknown: the default less the wait
    opts = {"hour_kernel_h": None, "margin_kwh": 0.0, "weight": "ev_energy"}
    idle = build_policy(k, floor_wait=True, **opts)
    moving = build_policy(k, floor_wait=False, **opts)
    none = build_policy(k, floor_share=0.0, **opts)
    b = moving.trie.walk(["a", "b"])
    assert abs(idle.a_exact[b, 12] - 0.08) < 1e-12
    assert abs(moving.a_exact[b, 12] - max(none.a_exact[b, 12], 0.008)) < 1e-12 and moving.a_exact[b, 12] < 0.08
    assert moving.params["floor_wait"] is False and idle.params["floor_wait"] is True
