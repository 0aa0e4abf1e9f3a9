"""Precomputed schedules: the closed form x_i(E) = clamp((E - a)/c, 0, 1) (Problems 1/3) and the
Problem 2 breakpoints, each checked against re-solving the LP; the plan stage on real tables."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.plan.knapsack import solve_knapsack
from pipeline.plan.problems import KnapsackLP, RobustLP, RobustThreshold, interpolate
from pipeline.plan.schedule import closed_form, x_closed_form


def random_problem(rng, n, m):
    e = rng.uniform(0.001, 0.05, n)
    routes = [np.unique(np.concatenate([[0], rng.choice(np.arange(1, n), rng.integers(1, n), replace=False)]))
              for _ in range(m)]
    cnt = rng.integers(1, 100, m)
    p = np.zeros(n)
    for r, c in zip(routes, cnt):
        p[r] += c
    p /= cnt.sum()
    return e, routes, p, rng.uniform(1, 100, n)


def test_closed_form_matches_lp_on_budget_grid():
    rng = np.random.default_rng(3)
    for _ in range(20):
        n = int(rng.integers(2, 25))
        e, routes, p, d = random_problem(rng, n, int(rng.integers(1, 6)))
        cost = p * e
        ratio = np.vstack([d, rng.uniform(1, 100, n)])  # two "hours"
        a, c = closed_form(cost, ratio, 0)
        for h in range(2):
            lp = KnapsackLP(cost, ratio[h])
            for E in np.linspace(0, cost.sum() * 1.1, 60):
                _, x, _ = lp.solve(E)
                assert x_closed_form(a[h], c[h], E) == pytest.approx(x[0], abs=1e-9)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 30), st.integers(0, 4)), min_size=1, max_size=10),
       st.integers(0, 200))
def test_closed_form_with_ties_matches_knapsack(items, budget_milli):
    """Ties (equal d) share one denominator c, the tie group's cost; zero-cost origins get x = 1."""
    cost = np.array([k / 1000 for k, _ in items])
    cost[0] = max(cost[0], 0.0)
    ratio = np.array([[float(r) for _, r in items]])
    a, c = closed_form(cost, ratio, 0)
    E = budget_milli / 1000
    assert x_closed_form(a[0], c[0], E) == pytest.approx(solve_knapsack(cost, ratio[0], E).x[0], abs=1e-12)


def test_problem2_closed_form_breakpoints_and_direct_solves_agree():
    """Three independent answers for Problem 2's x_i(E): the threshold closed form
    clamp((E - a)/ē_i, 0, 1), the parametric breakpoint trace, and direct HiGHS solves."""
    rng = np.random.default_rng(11)
    worst = 0.0
    for _ in range(30):
        n = int(rng.integers(3, 40))
        e, routes, p, d = random_problem(rng, n, int(rng.integers(1, 10)))
        traced = RobustLP(e, routes, p * d * e).breakpoints(0)
        a = RobustThreshold(e, routes, 0).threshold(p * d * e, d[0])
        direct = RobustLP(e, routes, p * d * e)
        emax = direct.route_energy.max()
        assert traced[0][0] == 0.0 and traced[-1] == (pytest.approx(emax), pytest.approx(1.0))
        for E in np.concatenate([np.linspace(0, emax * 1.1, 80), [bp[0] for bp in traced]]):
            _, x, _ = direct.solve(E)
            closed = x_closed_form(a, e[0], E)
            worst = max(worst, abs(x[0] - interpolate(traced, E)), abs(x[0] - closed))
    assert worst <= 1e-7


# ---- the plan stage on tables (``planned_db``: tests/plan_fixtures.py) ---------------------

def _optimal_with(con, seg, hour, E, x_origin):
    from pipeline.constructs.schedule import SegmentData
    from pipeline.plan.inputs import load_inputs
    from pipeline.plan.solve import prepare

    inp = load_inputs(con, "v1")
    routes = tuple(inp.routes_through(seg))
    sd = {s: SegmentData(float(inp.energy[k]), float(inp.density[hour, k])) for s, k in inp.index.items()}
    pr = prepare("robust", seg, E, routes, sd, frozenset())
    free = RobustLP(pr.e, pr.route_cols, pr.value)
    _, _, best = free.solve(E)
    fixed = RobustLP(pr.e, pr.route_cols, pr.value)
    col = pr.seg_ids.index(seg)
    fixed.lp.set_col_bounds(np.array([col]), np.array([x_origin]), np.array([x_origin]))
    st_, _, obj = fixed.solve(E)
    return st_ == "optimal" and obj >= best - 1e-9


@pytest.mark.parametrize("problem", ["expected", "flow", "robust"])
def test_plan_stage_rows_agree_with_resolving(planned_db, problem):
    from pipeline.db import connect
    from pipeline.plan.stage import plan, schedule_show

    con = connect(planned_db)
    out = plan(con, "v1", problem)
    assert out["rows"] == 7 * 24
    assert out["vehicles"]["v1"]["missing_density_segment_hours"] == 1
    n, miss = con.execute("SELECT count(*), count(*) FILTER (density_missing) FROM schedules "
                          "WHERE vehicle_id='v1' AND problem=?", [problem]).fetchone()
    assert (n, miss) == (168, 1)
    assert json.loads(con.execute("SELECT any_value(inputs) FROM schedules").fetchone()[0])["routes"] == 3
    for seg in ("s1", "s2", "s5", "s6"):
        for hour in (3, 17):
            for E in (0.0, 0.03, 0.08):
                r = schedule_show(con, "v1", seg, E, hour, problem)
                if abs(r["x"] - r["x_resolved"]) > 1e-7:
                    # Several optima (a segment with 0 persons costs nothing to skip): the stored
                    # x must still be the origin's value in *an* optimal plan.
                    assert problem == "robust", (seg, hour, E)
                    assert _optimal_with(con, seg, hour, E, r["x"]), (seg, hour, E)
    again = plan(con, "v1", problem)  # rerun replaces, never duplicates
    assert again["rows"] == con.execute("SELECT count(*) FROM schedules WHERE problem=?", [problem]).fetchone()[0]
    con.close()


def test_plan_cli_and_schedule_show(kerb, planned_db):
    cp = kerb("plan", "--vehicle", "v1", "--problem", "flow", "--energy", "max", "--json", db=planned_db)
    assert cp.returncode == 0, cp.stderr
    assert json.loads(cp.stdout)["rows"] == 168
    cp = kerb("schedule", "show", "--vehicle", "v1", "--segment", "s1", "--budget-kwh", "0.02", "--hour", "8",
              "--json", db=planned_db)
    assert cp.returncode == 0, cp.stderr
    r = json.loads(cp.stdout)
    assert r["problem"] == "flow" and r["energy"] == "max" and 0 <= r["x"] <= 1
    assert [p["route_id"] for p in r["planned"]] == ["A", "B"]
    assert r["expected_energy_kwh"] <= 0.02 + 1e-9
    cp = kerb("schedule", "show", "--vehicle", "v1", "--segment", "nope", "--budget-kwh", "0.02", "--hour", "8",
              db=planned_db)
    assert cp.returncode == 2 and "nope" in cp.stderr
    cp = kerb("plan", "--vehicle", "ghost", db=planned_db)
    assert cp.returncode == 2 and "ghost" in cp.stderr
