"""Planner: Problems 1-3, green zones, fleets with caps (paper's worked example and Y network),
the exact knapsack path against HiGHS, and the instance parser."""

from __future__ import annotations

import json
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pipeline.constructs.route import Route
from pipeline.constructs.schedule import Instance, SegmentData
from pipeline.errors import KerbError
from pipeline.plan.examples import four_routes, worked_example, y_network
from pipeline.plan.instance import load_instance, parse_instance
from pipeline.plan.knapsack import solve_knapsack
from pipeline.plan.problems import KnapsackLP, RobustLP
from pipeline.plan.solve import solve_instance

def _solve_cli(kerb, tmp_path, inst: dict, name="inst.json"):
    p = tmp_path / name
    p.write_text(json.dumps(inst))
    cp = kerb("solve", str(p), "--json")
    assert cp.returncode == 0, cp.stderr
    return json.loads(cp.stdout)


def test_y_network_problem1_ties_equal(kerb, tmp_path):
    r = _solve_cli(kerb, tmp_path, y_network("expected"))
    assert r["status"] == "optimal"
    assert r["pollutant_units"]["r3"] == pytest.approx(1600)
    for g in ("from_r1", "from_r2"):
        assert all(v == pytest.approx(0.2) for v in r["x"][g].values())  # tie: equal x on r1/r2 and r3


def test_y_network_problem3(kerb, tmp_path):
    r = _solve_cli(kerb, tmp_path, y_network("flow"))
    assert r["status"] == "optimal"
    assert r["pollutant_units"]["r3"] == pytest.approx(1200)
    assert r["x"]["from_r1"] == pytest.approx({"r1": 0.0, "r3": 0.4})


def test_y_network_cap_infeasible_reports_best(kerb, tmp_path):
    r = _solve_cli(kerb, tmp_path, y_network("flow", pollutant_caps={"r3": 800}))
    assert r["status"] == "infeasible"
    assert "pollutant_caps.r3" in r["message"] and "1200" in r["message"]
    assert r["best_achievable"]["value"] == pytest.approx(1200)
    assert r["pollutant_units"]["r3"] == pytest.approx(1200)  # the plan that reaches it


def test_y_network_cap_feasible_is_met():
    inst = parse_instance(y_network("expected", pollutant_caps={"r3": 1300}))
    s = solve_instance(inst)
    assert s.status == "optimal"
    assert s.pollutant_units["r3"] <= 1300 + 1e-6
    # still within every group's budget
    assert all(v <= 0.01 + 1e-9 for v in s.expected_energy_kwh.values())


def test_y_network_green_zone(kerb, tmp_path):
    r = _solve_cli(kerb, tmp_path, y_network("flow", budget=0.04, green_zones=["r3"]))
    assert r["status"] == "optimal"
    u = r["pollutant_units"]
    assert (u["r1"], u["r2"], u["r3"]) == (pytest.approx(400), pytest.approx(400), pytest.approx(0))


def test_green_zone_over_budget_is_infeasible():
    inst = parse_instance(y_network("expected", budget=0.01, green_zones=["r3"]))
    s = solve_instance(inst)
    assert s.status == "infeasible"
    assert "green_zones" in s.message and "0.025" in s.message


WORKED = worked_example()


def test_worked_example_probabilities(kerb, tmp_path):
    r = _solve_cli(kerb, tmp_path, WORKED)
    want = {"r1": Fraction(1), "r2": Fraction(3, 7), "r3": Fraction(1, 7), "r4": Fraction(6, 7), "r5": Fraction(4, 7)}
    assert r["probabilities"] == pytest.approx({k: float(v) for k, v in want.items()}, abs=1e-15)
    # Problem 2 on the same instance: each of the paper's three route constraints holds.
    r2 = _solve_cli(kerb, tmp_path, worked_example("robust"), "robust.json")
    x, e = r2["x"], {k: v["energy_kwh"] for k, v in WORKED["segments"].items()}
    for route in WORKED["routes"]:
        assert sum(e[s] * x[s] for s in route["segments"]) <= 0.05 + 1e-9
    assert r2["worst_route_energy_kwh"] <= 0.05 + 1e-9


def _prep(energy, problem="expected"):
    from pipeline.plan.solve import prepare

    rt, segs, mean, mx, dens = four_routes()
    sd = {s: SegmentData(energy[s], dens[s]) for s in segs}
    return prepare(problem, "r1", 0.0, rt, sd, frozenset())


def test_four_route_budget_sweep_problem1_problem2():
    rt, segs, mean, mx, dens = four_routes()
    pr_mean, pr_max = _prep(mean), _prep(mx)
    p = dict(zip(pr_mean.seg_ids, pr_mean.p))
    assert [p[s] for s in ("a2", "b2", "c2", "d2")] == pytest.approx([0.4, 0.3, 0.2, 0.1])
    budgets = np.linspace(0.0, 0.22, 1000)
    total = float(pr_mean.cost.sum())
    m_avg = KnapsackLP(pr_mean.cost, pr_mean.ratio)        # built once ...
    m_max = KnapsackLP(pr_max.cost, pr_max.ratio)
    m_rob = RobustLP(pr_mean.e, pr_mean.route_cols, pr_mean.value)
    models = (m_avg.lp.h, m_max.lp.h, m_rob.lp.h)
    below = 0
    for E in budgets:                                      # ... only the budget changes
        st1, x1, j_avg = m_avg.solve(E)
        st2, x2, _ = m_max.solve(E)
        st3, x3, _ = m_rob.solve(E)
        assert st1 == st2 == st3 == "optimal"
        used = float(pr_mean.cost @ x1)
        if E < total:
            below += 1
            assert used == pytest.approx(E, abs=1e-9)      # the whole budget is spent
            assert float(pr_max.cost @ x2) == pytest.approx(E, abs=1e-9)
        else:
            assert used == pytest.approx(total, abs=1e-9)
        # Max-Forecast plan scored by the Average-Forecast objective (mean energies): never better,
        # because it is feasible for the Average problem (Σ p ē_mean x <= Σ p ē_max x <= E).
        assert float(pr_mean.value @ x2) <= j_avg + 1e-9
        # Problem 2: no route exceeds the budget.
        assert (pr_mean.route_energy(x3) <= E + 1e-9).all()
        # exact path agrees with HiGHS
        assert solve_knapsack(pr_mean.cost, pr_mean.ratio, E).objective == pytest.approx(j_avg, abs=1e-9)
    assert below > 500
    assert models == (m_avg.lp.h, m_max.lp.h, m_rob.lp.h) and m_avg.lp.h.getNumCol() == len(pr_mean.seg_ids)


@st.composite
def instances(draw):
    n = draw(st.integers(1, 9))
    segs = [f"s{k}" for k in range(n)]
    grid = st.integers(0, 50).map(lambda k: k / 1000)
    sd = {s: SegmentData(draw(grid), float(draw(st.integers(0, 5))) * 10, float(draw(st.integers(1, 3))))
          for s in segs}
    nr = draw(st.integers(1, 4))
    routes = []
    for k in range(nr):
        tail = draw(st.lists(st.sampled_from(segs), min_size=0, max_size=6, unique=True))
        routes.append(Route(f"R{k}", tuple(["s0"] + [s for s in tail if s != "s0"]), draw(st.integers(1, 9))))
    green = frozenset(draw(st.lists(st.sampled_from(segs), max_size=2)))
    return Instance(problem=draw(st.sampled_from(["expected", "flow"])), segments=sd,
                    budget_kwh=draw(st.integers(0, 150)) / 1000, origin="s0", routes=tuple(routes),
                    green_zones=green)


@settings(max_examples=1000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(instances())
def test_exact_path_equals_highs(inst):
    a = solve_instance(inst, "exact")
    b = solve_instance(inst, "highs")
    assert a.status == b.status
    if a.status == "optimal":
        assert abs(a.objective - b.objective) <= 1e-9
        assert a.expected_energy_kwh <= inst.budget_kwh + 1e-9


def test_bad_instance_cli_names_field(kerb, tmp_path):
    bad = dict(WORKED, segments=dict(WORKED["segments"], r2={"energy_kwh": "lots"}))
    p = tmp_path / "bad.json"
    p.write_text(json.dumps(bad))
    cp = kerb("solve", str(p))
    assert cp.returncode == 2
    assert cp.stderr.strip().count("\n") == 0
    assert "segments.r2.energy_kwh" in cp.stderr and "Traceback" not in cp.stderr
    p.write_text("{not json")
    cp = kerb("solve", str(p))
    assert cp.returncode == 2 and "not valid JSON" in cp.stderr


json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-5, 5) | st.floats(allow_nan=True) | st.text(max_size=4),
    lambda kids: st.lists(kids, max_size=3) | st.dictionaries(st.text(max_size=4), kids, max_size=3),
    max_leaves=12,
)
FIELDS = ["problem", "budget_kwh", "origin", "routes", "segments", "green_zones", "fleet", "pollutant_caps"]


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(FIELDS + ["routes.0", "routes.0.segments", "segments.r1", "segments.r1.energy_kwh",
                                 "fleet.0", "fleet.0.routes"]), json_values)
def test_parser_fuzz_never_crashes(path, value):
    doc = json.loads(json.dumps(y_network() if path.startswith("fleet") else WORKED))
    keys = path.split(".")
    node = doc
    try:
        for k in keys[:-1]:
            node = node[int(k)] if isinstance(node, list) else node[k]
        if isinstance(node, list):
            node[int(keys[-1])] = value
        else:
            node[keys[-1]] = value
    except (KeyError, IndexError, TypeError):
        return
    try:
        inst = parse_instance(doc, "fuzz.json")
    except KerbError as e:
        assert str(e).startswith("fuzz.json: ")
        return
    solve_instance(inst)  # a valid instance must also solve without error


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=60))
def test_loader_fuzz_bytes(tmp_path_factory, blob):
    """Any bytes: an Instance, or one KerbError line that names the file — never another exception."""
    p = tmp_path_factory.mktemp("fz") / "x.json"
    p.write_bytes(blob)
    try:
        inst = load_instance(p)
    except KerbError as e:
        assert str(e).startswith(f"{p}: ") and "\n" not in str(e), str(e)
        return
    assert isinstance(inst, Instance), inst
