"""The adaptive policy: the exact Bellman DP over a scenario tree against the scenario-tree LP
with non-anticipativity constraints (HiGHS), its thresholds, and budget safety."""

from __future__ import annotations

import numpy as np

from pipeline.plan.bellman import Pieces, mix, solve_tree
from pipeline.plan.cost import COST_FLOOR_KWH
from pipeline.plan.problems import SparseLP

N_TREES = 520


def random_tree(rng):
    """A random tree: parent before child, conditional probabilities with some mass ending."""
    n = int(rng.integers(1, 26))
    parent = [-1] + [int(rng.integers(-1, k)) if rng.random() < 0.25 else k - 1 for k in range(1, n)]
    # sometimes a real branching structure: attach to any earlier node
    parent = [p if rng.random() < 0.6 else (int(rng.integers(-1, k)) if k else -1) for k, p in enumerate(parent)]
    kids: dict[int, list[int]] = {}
    for k, p in enumerate(parent):
        kids.setdefault(p, []).append(k)
    prob = np.zeros(n)
    for p, ks in kids.items():
        end = rng.uniform(0.0, 0.5) if rng.random() < 0.5 else 0.0
        share = rng.dirichlet(np.ones(len(ks))) * (1 - end)
        prob[ks] = share
        if rng.random() < 0.2 and len(ks) == 1:
            prob[ks] = 1.0  # a chain (the in-place path of the DP)
    cost = rng.uniform(0.002, 0.05, n)
    cost[rng.random(n) < 0.08] = 0.0
    weight = rng.uniform(0.0, 5.0, n) * (rng.random(n) > 0.1)
    if rng.random() < 0.3:  # ties
        weight = np.round(weight) * cost
    return parent, prob, cost, weight


def scenario_lp(parent, prob, cost, weight, budget):
    """max Σ_ω P(ω) Σ_{n∈ω} w_n x_{ω,n}  s.t.  Σ_{n∈ω} c_n x_{ω,n} <= E for every scenario ω,
    x_{ω,n} = x_{ω',n} for scenarios sharing n (non-anticipativity), 0 <= x <= 1."""
    n = len(parent)
    reach = np.zeros(n)
    kids = [[] for _ in range(n)]
    for k in range(n):
        reach[k] = prob[k] * (reach[parent[k]] if parent[k] >= 0 else 1.0)
        if parent[k] >= 0:
            kids[parent[k]].append(k)
    scen = []
    for k in range(n):
        stop = reach[k] - sum(reach[c] for c in kids[k])
        if stop > 1e-15:
            path, j = [], k
            while j >= 0:
                path.append(j)
                j = parent[j]
            scen.append((stop, path[::-1]))
    cols, obj = [], []
    for w, path in scen:
        for node in path:
            cols.append((len(scen), node))
            obj.append(w * weight[node])
    col_of, k = [], 0
    for _, path in scen:
        col_of.append({node: k + i for i, node in enumerate(path)})
        k += len(path)
    rows, lo, hi = [], [], []
    for s, (_, path) in enumerate(scen):
        rows.append((np.array([col_of[s][v] for v in path]), np.array([cost[v] for v in path])))
        lo.append(-np.inf)
        hi.append(budget)
    first: dict[int, int] = {}
    for s, (_, path) in enumerate(scen):
        for v in path:
            if v in first:
                rows.append((np.array([col_of[s][v], first[v]]), np.array([1.0, -1.0])))
                lo.append(0.0)
                hi.append(0.0)
            else:
                first[v] = col_of[s][v]
    m = len(obj)
    status, _, val = SparseLP(np.array(obj), np.zeros(m), np.ones(m), rows, np.array(lo), np.array(hi)).solve()
    assert status == "optimal"
    return val, scen


def policy_value(parent, prob, cost, weight, a, scen, budget):
    """Expected value of x_n(E) = clamp((E − a_n)/c_n, 0, 1) applied along every scenario."""
    total = 0.0
    for p, path in scen:
        left = budget
        for v in path:
            x = 1.0 if cost[v] <= 0 else min(max((left - a[v]) / cost[v], 0.0), 1.0)
            assert x * cost[v] <= left + 1e-15  # never more than the energy left
            left -= x * cost[v]
            total += p * weight[v] * x
    return total


def test_dp_equals_scenario_tree_lp_on_random_trees():
    rng = np.random.default_rng(2026)
    worst, worst_policy = 0.0, 0.0
    for _ in range(N_TREES):
        parent, prob, cost, weight = random_tree(rng)
        budget = float(rng.uniform(0.0, 1.1) * cost.sum())
        a, root = solve_tree(parent, prob, cost, weight)
        lp, scen = scenario_lp(parent, prob, cost, weight, budget)
        dp = root.value(budget)
        scale = max(abs(lp), 1e-12)
        worst = max(worst, abs(dp - lp) / scale)
        # the thresholds themselves reach the optimum (not only the value function)
        worst_policy = max(worst_policy, abs(policy_value(parent, prob, cost, weight, a, scen, budget) - lp) / scale)
        assert (a >= 0).all()
    print(f"DP vs scenario-tree LP: {N_TREES} random trees, largest relative gap {worst:.3g} "
          f"(thresholds replayed: {worst_policy:.3g})")
    assert worst <= 1e-9
    assert worst_policy <= 1e-9


def test_mix_is_the_probability_weighted_sum():
    f = Pieces([-5.0, -2.0], [0.1, 0.2], 1.0)
    g = Pieces([-4.0, -3.0, -1.0], [0.05, 0.1, 0.3], 0.0)
    h = mix([(0.3, f), (0.7, g)])
    for e in np.linspace(0, 0.6, 61):
        assert h.value(e) == np.float64(0.3 * f.value(e) + 0.7 * g.value(e)) or \
            abs(h.value(e) - (0.3 * f.value(e) + 0.7 * g.value(e))) < 1e-12
    assert all(k1 <= k2 for k1, k2 in zip(h.keys, h.keys[1:]))  # slopes stay sorted


def test_budget_safety_on_random_trips():
    """Realised costs within x·c_n (+ the reserve r_n when x > 0) with the floor a_n >= r_n (the
    default ``floor_share=1``): the energy left never goes below 0 by the plan alone."""
    rng = np.random.default_rng(7)
    for _ in range(200):
        parent, prob, cost, weight = random_tree(rng)
        cost = np.maximum(cost, COST_FLOOR_KWH)  # as the policy plans them (a free segment still has a reserve)
        reserve = rng.uniform(0.0, 0.004, len(parent))
        a, _ = solve_tree(parent, prob, cost, weight)
        a = np.maximum(a, reserve)  # the policy's floor (pipeline.plan.policy)
        kids = [[] for _ in range(len(parent) + 1)]
        for k, p in enumerate(parent):
            kids[p].append(k)
        for _ in range(5):
            left, node = float(rng.uniform(0.0, 0.3)), -1
            while True:
                ks = kids[node]
                ps = np.array([prob[k] for k in ks])
                if not ks or rng.random() > ps.sum():
                    break
                node = ks[int(rng.choice(len(ks), p=ps / ps.sum()))]
                c = cost[node]
                x = 1.0 if c <= 0 else min(max((left - a[node]) / c, 0.0), 1.0)
                realised = x * c * rng.uniform(0.0, 1.0) + (reserve[node] * rng.uniform() if x > 0 else 0.0)
                left -= realised
                assert left >= -1e-15
