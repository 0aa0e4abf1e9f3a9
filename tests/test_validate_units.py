"""Validation pieces without SUMO: the online strategies on the paper's worked example, the
fractional segment index, the metrics, and the Chromium helper's error detection."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pipeline.validate.replay import Run
from pipeline.validate.pieces import TAIL, FractionIndex, base_segment
from pipeline.validate.strategies import Context, PlanData, decide_fraction, forecast, plan, sweep_budgets

# The paper's example: r1 r2 r3 (100 times), r1 r2 r4 (200), r1 r5 r4 (400).
ROUTES = [("R1", ("r1", "r2", "r3"), 100.0), ("R2", ("r1", "r2", "r4"), 200.0), ("R3", ("r1", "r5", "r4"), 400.0)]
E = {"r1": 0.02, "r2": 0.03, "r3": 0.05, "r4": 0.04, "r5": 0.06}
D = {"r1": 10.0, "r2": 50.0, "r3": 80.0, "r4": 5.0, "r5": 20.0}


def data() -> PlanData:
    return PlanData(routes=ROUTES, e_mean=E, e_max={s: 1.5 * v for s, v in E.items()},
                    density={s: np.full(24, d) for s, d in D.items()})


def test_forecast_is_the_papers_probabilities_and_prefix_conditions_it():
    fc = forecast(ROUTES, "r1", None)
    p = dict(zip(fc.segs, fc.p))
    assert p == pytest.approx({"r1": 1, "r2": 3 / 7, "r3": 1 / 7, "r4": 6 / 7, "r5": 4 / 7})
    fc = forecast(ROUTES, "r2", ["r1", "r2"])
    assert dict(zip(fc.segs, fc.p)) == pytest.approx({"r2": 1, "r3": 1 / 3, "r4": 2 / 3})
    assert forecast(ROUTES, "nowhere", None) is None


def test_average_spends_expected_budget_and_prefers_dense_segments():
    d = data()
    fc = forecast(ROUTES, "r1", None)
    x = plan(d, "expected", "mean", fc, 0.03, 12)
    cost = fc.p * d.energy(fc.segs)
    assert float(cost @ x) == pytest.approx(0.03)
    xs = dict(zip(fc.segs, x))
    assert xs["r3"] == 1.0 and xs["r4"] == 0.0  # densest first, sparsest last


def test_max_forecast_spends_less_energy_than_average():
    d = data()
    fc = forecast(ROUTES, "r1", None)
    xa = plan(d, "expected", "mean", fc, 0.03, 12)
    xm = plan(d, "expected", "max", fc, 0.03, 12)
    cost = fc.p * d.energy(fc.segs)
    assert float(cost @ xm) < float(cost @ xa)


def test_robust_holds_on_every_route():
    d = data()
    fc = forecast(ROUTES, "r1", None)
    x = plan(d, "robust", "max", fc, 0.05, 12)
    e = d.energy(fc.segs, "max")
    for col in fc.route_cols:
        assert float(e[col] @ x[col]) <= 0.05 + 1e-9


def test_decide_fraction_per_strategy():
    d = data()
    ctx = Context("r1", ["r1"], 0.05, 12, ["r1", "r5", "r4"])
    # None-Opt: one fraction = E / sum p_s max e_s.
    need = sum(p * 1.5 * E[s] for s, p in {"r1": 1, "r2": 3 / 7, "r3": 1 / 7, "r4": 6 / 7, "r5": 4 / 7}.items())
    assert decide_fraction("none_opt", d, ctx) == pytest.approx(0.05 / need)
    assert decide_fraction("depleting", d, ctx) == 1.0
    assert decide_fraction("depleting", d, Context("r1", ["r1"], 0.01, 12)) == pytest.approx(0.5)
    # The oracle knows the true route r1 r5 r4 (p = 1): r5 (d 20) outranks r1 (d 10) and takes all of the
    # 0.05 kWh (it needs 0.06), so r1 gets nothing.
    assert decide_fraction("oracle", d, ctx) == 0.0
    assert decide_fraction("average", d, Context("nowhere", ["nowhere"], 0.05, 12)) == 0.0
    for name in ("none_opt", "average", "max", "robust", "flow", "depleting", "oracle"):
        assert decide_fraction(name, d, Context("r1", ["r1"], 0.0, 12, ["r1"])) == 0.0


def test_sweep_budgets_mean_fraction_orders_by_density():
    segs, mx = sweep_budgets(data(), "r1", 12, 0.22, n=200)
    m = dict(zip(segs, mx))
    assert m["r3"] > m["r2"] > m["r5"] > m["r1"] > m["r4"]


def test_fraction_index_splits_a_segment_over_two_edges():
    # Segment A (200 m) lies on e1 [0, 120] and e2 [0, 80]; segment B on e2 [80, 180].
    idx = FractionIndex([("A", "e1", 0, 120, 0, 120), ("A", "e2", 0, 80, 120, 200), ("B", "e2", 80, 180, 0, 100)])
    assert idx.locate("e2", 10) == "A"  # undecided: the head spans the whole segment
    idx.fraction["A"] = 0.75  # the first 150 m electric: cut on e2 at 30 m
    assert [p for p, _, _ in idx.on_edge("e1")] == ["A"]
    assert idx.on_edge("e2")[:2] == [("A", 0.0, 30.0), ("A" + TAIL, 30.0, 80.0)]
    assert idx.locate("e2", 29) == "A" and idx.locate("e2", 31) == "A" + TAIL and idx.locate("e2", 90) == "B"
    assert idx.locate(":j_0", 3, "e2") == "A"
    idx.fraction["A"] = 0.0
    assert idx.locate("e1", 5) == "A" + TAIL
    idx.reset()
    assert idx.locate("e1", 5) == "A" and base_segment("A" + TAIL) == "A"


def test_fraction_index_drives_heads_petrol_below_the_minimum_speed():
    idx = FractionIndex([("A", "e1", 0, 100, 0, 100)])
    idx.reset(min_speed_ms=1.0)
    idx.fraction["A"] = 0.5
    assert idx.on_edge("e1") == [("A", 0.0, 50.0), ("A" + TAIL, 50.0, 100.0)]  # no speed yet: as planned
    idx.speed_ms = 0.3  # standing: the head is presented as petrol, so the controller switches
    assert idx.on_edge("e1") == [("A" + TAIL, 0.0, 100.0)]
    idx.speed_ms = 1.0
    assert idx.locate("e1", 10) == "A"
    idx.reset()  # a run without the rule
    idx.fraction["A"], idx.speed_ms = 0.5, 0.0
    assert idx.locate("e1", 10) == "A"


def test_segment_table_folds_pieces_and_books_exposure():
    from pipeline.validate.metrics import run_summary, segment_table

    # The last step is on an edge without segment (NaN once in a DataFrame): not booked.
    steps = pd.DataFrame({
        "t": [1.0, 2.0, 3.0, 4.0, 5.0], "segment_id": ["A", "A", "A" + TAIL, "B" + TAIL, np.nan],
        "edge": ["e1", "e1", "e2", "e2", "e9"], "speed_ms": [10.0] * 5, "ev": [True, True, False, False, False],
        "elec_wh": [5.0, 5.0, 0.0, 0.0, 0.0], "co2_mg": [0.0, 0.0, 900.0, 800.0, 700.0],
        "nox_mg": [0.0, 0.0, 2.0, 1.0, 1.0], "pmx_mg": [0.1] * 5})
    run = Run("T", "average", 8, steps, [{"segment_id": "A", "x": 0.6}, {"segment_id": "B", "x": 0.0}],
              True, False, 1.0, 4.0)
    persons = pd.DataFrame({"sumo_edge_id": ["e2"], "minute": [0], "persons_present": [3.0]})
    seg = segment_table(run, lambda s, h: {"A": 100.0, "B": 10.0}[s], persons)
    assert list(seg["segment_id"]) == ["A", "B"]
    a = seg.iloc[0]
    assert a["ev_m"] == 20.0 and a["length_m"] == 30.0 and a["elec_kwh"] == pytest.approx(0.01)
    assert a["exposure_nox_density"] == 200.0 and a["exposure_nox_sumo"] == 6.0
    s = run_summary(run, seg, 0.005)
    assert s["overrun"] and s["clean_air"] == pytest.approx(60.0) and s["energy_used_kwh"] == pytest.approx(0.01)
    assert s["guard_cut_ev_m"] == 0.0
    # A guard cut at t = 1.5: A was planned 60 % electric over its 30 m (18 m) and drove 20 m.
    run.guard_cut, run.guard_cut_t = True, 1.5
    assert run_summary(run, seg, 0.005)["guard_cut_ev_m"] == 0.0
    run.decisions[0]["x"] = 1.0
    seg = segment_table(run, lambda s, h: {"A": 100.0, "B": 10.0}[s], persons)
    assert run_summary(run, seg, 0.005)["guard_cut_ev_m"] == pytest.approx(10.0)


def test_chromium_helper_sees_console_errors(tmp_path):
    from tests.chromium import render

    page = tmp_path / "bad.html"
    page.write_text('<html><body><p>x</p><script>console.error("boom"); undefinedFn()</script></body></html>')
    _, errors = render(page, tmp_path / "bad.png", size="400,300")
    assert any("boom" in e for e in errors) and any("undefinedFn" in e for e in errors)


def _drive_worst_case(d: PlanData, route: tuple[str, ...], budget: float, planner: PlanData) -> float:
    """Energy left after driving ``route`` online under Robust, each segment realised at its
    worst case: x·ē_max + its allowance whenever x > 0 (the planner may not know the allowance)."""
    left = budget
    for k, s in enumerate(route):
        x = decide_fraction("robust", planner, Context(s, list(route[: k + 1]), left, 12))
        left -= (x * d.e_max[s] + d.reserve(s)) if x > 0 else 0.0
    return left


def test_robust_reserve_keeps_the_budget_at_worst_case_execution():
    from pipeline.mine.allowance import Allowance

    # Executed heads cost up to 0.004-0.012 kWh more than x·ē_max (the replay's waits and starts).
    al = Allowance(per_segment={"r1": 0.004, "r2": 0.012, "r3": 0.006, "r4": 0.01, "r5": 0.008}, default_kwh=0.012)
    d = PlanData(routes=ROUTES, e_mean=E, e_max={s: 1.5 * v for s, v in E.items()},
                 density={s: np.full(24, v) for s, v in D.items()}, allowance=al)
    blind = data()  # the same knowledge without the allowance (session 1's Robust)
    worst_blind = 0.0
    for budget in np.linspace(0.001, 0.2, 60):
        for _, route, _ in ROUTES:
            assert _drive_worst_case(d, route, float(budget), d) >= -1e-12
            worst_blind = min(worst_blind, _drive_worst_case(d, route, float(budget), blind))
    assert worst_blind < -0.005  # without the reserve the same worst case overruns
    # The reserve is the current segment's allowance: Robust at E equals blind Robust at E - a_i.
    assert decide_fraction("robust", d, Context("r1", ["r1"], 0.05, 12)) == pytest.approx(
        decide_fraction("robust", blind, Context("r1", ["r1"], 0.046, 12)))
    assert decide_fraction("robust", d, Context("r2", ["r1", "r2"], 0.012, 12)) == 0.0
    assert decide_fraction("average", d, Context("r1", ["r1"], 0.05, 12)) == decide_fraction(
        "average", blind, Context("r1", ["r1"], 0.05, 12))  # only Robust keeps a reserve


def test_allowance_measures_the_wait_before_and_the_head_of_a_traversal(tmp_path):
    from pipeline.db import connect
    from pipeline.mine.allowance import realisation_allowance

    con = connect(tmp_path / "k.duckdb")
    t0 = pd.Timestamp("2026-01-05 08:00:00", tz="UTC")
    # 10 s standing (engine off, 3.6 kW of auxiliaries), then segment A from t=10 to t=20:
    # a start from the light (30 kW for 5 s) and cruising (8 kW), then B cruising to t=30.
    speed = [0.0] * 10 + [10.0, 20.0, 30.0, 40.0, 50.0] + [50.0] * 16
    power = [3.6] * 10 + [30.0] * 5 + [8.0] * 16
    rows = [("v", t0 + pd.Timedelta(seconds=k), v, False, p) for k, (v, p) in enumerate(zip(speed, power))]
    con.executemany("INSERT INTO can_signals (vehicle_id, t, speed_kmh, engine_running, hv_power_kw) "
                    "VALUES (?, ?, ?, ?, ?)", rows)
    con.executemany("INSERT INTO matched_segments (vehicle_id, trip_id, seq, segment_id, t_enter, t_exit) "
                    "VALUES ('v', 'T1', ?, ?, ?, ?)",
                    [(0, "A", t0 + pd.Timedelta(seconds=10), t0 + pd.Timedelta(seconds=20)),
                     (1, "B", t0 + pd.Timedelta(seconds=20), t0 + pd.Timedelta(seconds=30))])
    al = realisation_allowance(con, "v", {"T1"})
    assert al.idle_kw == pytest.approx(3.6) and al.max_wait_s == 10.0
    # Independent check of the bound on A: for every head share x, the wait in front (EV idling)
    # plus the energy of the first x of the distance (and the step after) stays within
    # x·E_A + allowance, with equality somewhere (it is the smallest such allowance).
    t = np.arange(10, 21, dtype=float)
    v = np.array(speed[10:21]) / 3.6
    p = np.array(power[10:21])
    e = np.concatenate([[0], np.cumsum(0.5 * (p[1:] + p[:-1]))]) / 3600.0
    dist = np.concatenate([[0], np.cumsum(0.5 * (v[1:] + v[:-1]))])
    wait_kwh = 3.6 * 10 / 3600.0
    excess = [np.append(e[1:], e[-1])[j] - dist[j] / dist[-1] * e[-1] for j in range(len(t))]
    assert al.of("A") == pytest.approx(wait_kwh + max(excess))
    assert al.of("A") > wait_kwh + 0.005  # the start from the light is front-loaded
    # B: steady cruising, only the one-step overhang of the head; the wait allowance is the
    # longest wait seen in front of any segment (B's own 0 s says little about the next time).
    assert al.of("B") == pytest.approx(wait_kwh + 8.0 / 3600.0, rel=1e-6)
    assert al.of("unknown") == al.default_kwh == pytest.approx(al.of("A"))
    assert realisation_allowance(con, "v", set()).of("A") == 0.0
    # Passed MIN_PASSES times without a stop in front, B needs no wait reserve; A still does.
    rows, ms = [], []
    for k in range(1, 4):
        t1 = t0 + pd.Timedelta(hours=k)
        rows += [("v", t1 + pd.Timedelta(seconds=j), 50.0, False, 8.0) for j in range(12)]
        ms.append((f"T{k + 1}", "B", t1 + pd.Timedelta(seconds=1), t1 + pd.Timedelta(seconds=11)))
    con.executemany("INSERT INTO can_signals (vehicle_id, t, speed_kmh, engine_running, hv_power_kw) "
                    "VALUES (?, ?, ?, ?, ?)", rows)
    con.executemany("INSERT INTO matched_segments (vehicle_id, trip_id, seq, segment_id, t_enter, t_exit) "
                    "VALUES ('v', ?, 0, ?, ?, ?)", ms)
    al3 = realisation_allowance(con, "v", {"T2", "T3", "T4"})
    assert al3.of("B") == pytest.approx(8.0 / 3600.0, rel=1e-6) and al3.stop_segments == 0
    al4 = realisation_allowance(con, "v", {"T1", "T2", "T3", "T4"})
    assert al4.of("B") == pytest.approx(8.0 / 3600.0, rel=1e-6) and al4.of("A") == pytest.approx(al.of("A"))


def test_missing_or_nan_max_energy_never_reaches_a_plan():
    import pandas as pd

    from pipeline.plan.knowledge import _energy_tables

    # B's mined ē_max is NaN, C has none: both become ē_mean x the median max/mean ratio (1.5).
    en = pd.DataFrame({"segment_id": ["A", "B", "C", "D"], "mean_kwh": [0.02, 0.01, 0.04, 0.01],
                       "max_kwh": [0.03, float("nan"), None, 0.015]})
    _, got, fallback, ratio = _energy_tables(en)
    assert got == pytest.approx({"A": 0.03, "B": 0.015, "C": 0.06, "D": 0.015})
    assert ratio == pytest.approx(1.5) and fallback == pytest.approx(0.015)
    d = PlanData(routes=ROUTES, e_mean=E, e_max={**{s: 1.5 * v for s, v in E.items()}, "r5": float("nan")},
                 density={s: np.full(24, v) for s, v in D.items()}, fallback_kwh=0.02)
    assert np.isfinite(d.energy(["r5", "nowhere"], "max")).all()
    # None-Opt's fraction stays a share of the budget (min(1, E / NaN) would be 1: all electric).
    assert decide_fraction("none_opt", d, Context("r1", ["r1"], 0.01, 12)) < 0.5


def test_safety_net_guards_robust_and_the_shipped_policy():
    from pipeline.validate.stage import guarded_strategies

    names = ["shipped", "none_opt", "robust", "average"]
    assert guarded_strategies(names, guard=False, robust_net=True) == {"robust", "shipped"}
    assert guarded_strategies(["average"], guard=False, robust_net=True) == set()
    assert guarded_strategies(names, guard=True, robust_net=True) == set(names)
    assert guarded_strategies(names, guard=False, robust_net=False) is False


def test_report_map_without_the_strategy_it_shows():
    """A validation run without shipped/average (e.g. ``--strategies none_opt,robust``) still gets its
    map: no EV-fraction layer (folium refuses a tooltip on an empty layer), network and density drawn."""
    import numpy as np

    from pipeline.validate.report import folium_map

    net = [np.array([[-6.26, 53.34], [-6.25, 53.35]])]
    dens = [(net[0], 12.0)]
    html = folium_map([], dens, net, None).get_root().render()
    assert "road network" in html and "EV fraction (" not in html
    html = folium_map([(net[0], 0.5)], dens, net, "shipped").get_root().render()
    assert "EV fraction (shipped)" in html
