"""The hindsight bound's solver and the share-of-bound metric, without SUMO (the replayed bound
is checked in tests/test_validate.py)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from pipeline.validate import hindsight as hs


def _trav(rng: np.random.Generator, n: int) -> pd.DataFrame:
    """Aligned traversals as :func:`hindsight.align` returns them, with realistic spreads: some
    traversals regenerate (negative EV energy), some have no pedestrians, petrol mode spends a
    little electricity too."""
    e = rng.uniform(0.0, 0.05, n)
    e[rng.random(n) < 0.1] *= -0.3
    nox = rng.uniform(0.0, 40.0, n)
    dens = np.where(rng.random(n) < 0.2, 0.0, rng.lognormal(4.0, 1.0, n))
    d = {"segment_id": [f"s{k % max(n - 3, 1)}" for k in range(n)], "seq": np.arange(n), "density": dens}
    d["occ"] = pd.Series(d["segment_id"]).groupby(d["segment_id"]).cumcount().to_numpy()
    for c in hs.MIXED:
        d[f"{c}_p"] = rng.uniform(0, 1, n)
        d[f"{c}_e"] = rng.uniform(0, 1, n)
    d["elec_kwh_e"], d["elec_kwh_p"] = e, rng.uniform(0.0, 0.002, n)
    d["exposure_nox_density_p"], d["exposure_nox_density_e"] = nox * dens, np.zeros(n)
    return pd.DataFrame(d)


def _highs(trav: pd.DataFrame, budget: float) -> float:
    """The same bound as an LP in HiGHS: max Σ x (w_p − w_e) s.t. Σ e_p + Σ x (e_e − e_p) ≤ B."""
    from pipeline.plan.problems import SparseLP

    gain = (trav["exposure_nox_density_p"] - trav["exposure_nox_density_e"]).to_numpy()
    cost = (trav["elec_kwh_e"] - trav["elec_kwh_p"]).to_numpy()
    n = len(trav)
    lp = SparseLP(gain, np.zeros(n), np.ones(n), [(np.arange(n), cost)], np.array([-np.inf]),
                  np.array([budget - trav["elec_kwh_p"].sum()]))
    status, x, obj = lp.solve()
    assert status == "optimal"
    return obj


def test_bound_equals_highs_lp():
    rng = np.random.default_rng(7)
    worst = 0.0
    for k in range(200):
        trav = _trav(rng, int(rng.integers(3, 60)))
        base = float(trav["elec_kwh_p"].sum())  # all petrol must fit (else no x is feasible)
        budget = base + float(rng.uniform(0.0, 0.6 * max(trav["elec_kwh_e"].clip(lower=0).sum(), 1e-3)))
        b = hs.solve("t", trav, budget)
        ref = _highs(trav, budget)
        worst = max(worst, abs(b.avoided - ref) / max(abs(ref), 1.0))
        assert b.energy_kwh <= budget + 1e-9 or b.avoided == 0.0
        assert b.exposure == pytest.approx(trav["exposure_nox_density_p"].sum() - b.avoided)
        assert ((b.x >= 0) & (b.x <= 1)).all()
    assert worst < 1e-7, worst


def test_bound_takes_regenerating_traversals_and_spends_the_budget():
    trav = _trav(np.random.default_rng(1), 30)
    trav.loc[3, "elec_kwh_e"] = -0.01
    trav.loc[3, "exposure_nox_density_p"] = 5.0
    b = hs.solve("t", trav, 0.05)
    assert b.x[3] == 1.0
    # more EV energy on the route than the budget: the bound spends all of it
    assert b.energy_kwh == pytest.approx(0.05, abs=1e-12)
    seg = hs.bound_segments(b)
    assert seg["elec_kwh"].sum() == pytest.approx(b.energy_kwh)
    assert seg["exposure_nox_density"].sum() == pytest.approx(b.exposure)
    # the x of a segment driven twice is found by its occurrence
    twice = trav[trav["occ"] == 1]
    if len(twice):
        r = twice.iloc[0]
        assert b.x_of(r["segment_id"], 1) == b.x[int(r.name)]


def test_hindsight_share():
    from pipeline.validate.metrics import hindsight_share

    rows = []
    for tid, (ref, top, pol) in {"a": (100.0, 40.0, 70.0), "b": (50.0, 50.0, 50.0), "c": (80.0, 20.0, 90.0)}.items():
        rows += [{"trip_id": tid, "strategy": "none_opt", "exposure_nox_density": ref},
                 {"trip_id": tid, "strategy": "hindsight", "exposure_nox_density": top},
                 {"trip_id": tid, "strategy": "shipped", "exposure_nox_density": pol}]
    stats, per = hindsight_share(pd.DataFrame(rows), "none_opt")
    s = stats.set_index("strategy")
    assert s.loc["hindsight", "median"] == 1.0 and s.loc["none_opt", "median"] == 0.0
    assert s.loc["shipped", "trips"] == 2 and s.loc["shipped", "trips_without_gain"] == 1
    got = per[per["strategy"] == "shipped"].set_index("trip_id")["share"]
    assert got["a"] == pytest.approx(0.5) and got["c"] == pytest.approx(-1.0 / 6.0)


def test_pieces_keep_the_totals_and_put_the_head_first():
    """A run's steps folded into pieces: per traversal the pieces add up to its steps, and the
    piece number follows the distance driven into it (the NOx of a start lands in piece 0)."""
    from pipeline.validate.replay import Run

    rows = []
    t = 0
    for seg, n in (("a", 12), ("b", 7), ("a", 5)):
        for k in range(n):
            rows.append({"t": float(t), "segment_id": seg if k % 3 else seg + "#petrol", "speed_ms": 10.0,
                         "elec_wh": 1.0 + k, "nox_mg": 5.0 if k == 0 else 0.1})
            t += 1
    run = Run("t", "all_petrol", 8, pd.DataFrame(rows), [], True, False, 0.0, float(t))
    pc = hs.pieces(run, lambda s, h: {"a": 2.0, "b": 3.0}[s], k=4)
    st = pd.DataFrame(rows)
    assert pc["elec_kwh"].sum() == pytest.approx(st["elec_wh"].sum() / 1000.0)
    assert pc["nox_mg"].sum() == pytest.approx(st["nox_mg"].sum())
    assert list(pc.drop_duplicates("seq")["segment_id"]) == ["a", "b", "a"]
    assert (pc.groupby("seq")["piece"].min() == 0).all() and pc["piece"].max() == 3
    heads = pc[pc["piece"] == 0].set_index("seq")["nox_mg"]
    assert (heads >= 5.0).all()
    assert pc.loc[pc["segment_id"] == "b", "exposure_nox_density"].sum() == pytest.approx(
        3.0 * pc.loc[pc["segment_id"] == "b", "nox_mg"].sum())
    al = hs.align_pieces(pc, pc)
    assert len(al) == len(pc) and (al["occ"].max() == 1)


def test_pieces_keep_what_is_done_standing_at_a_traversal_start():
    """A wait booked to the start of a traversal (inside the junction before it, or a departure)
    is at distance 0: it belongs to the head piece and is never lost."""
    from pipeline.validate.replay import Run

    rows = [{"t": float(k), "segment_id": "a", "speed_ms": 0.0 if k < 3 else 8.0, "elec_wh": 2.0,
             "nox_mg": 4.0 if k < 3 else 1.0, "persons_present": 2.0} for k in range(10)]
    run = Run("t", "all_petrol", 8, pd.DataFrame(rows), [], True, False, 0.0, 10.0)
    pc = hs.pieces(run, lambda s, h: 1.0, k=5)
    assert pc["elec_kwh"].sum() == pytest.approx(0.020) and pc["nox_mg"].sum() == pytest.approx(19.0)
    assert pc["seconds"].sum() == pytest.approx(10.0) and pc["person_s"].sum() == pytest.approx(20.0)
    assert pc["exposure_nox_sumo"].sum() == pytest.approx(38.0)
    head = pc[pc["piece"] == 0].iloc[0]
    assert head["nox_mg"] >= 12.0 and head["seconds"] >= 3.0


def test_step_schedule_drives_the_bound_pieces_and_keeps_the_budget():
    """The bound's electric pieces become electric steps: a step is electric when they cover at
    least half of its distance (a standing step: its piece's x); over budget, the least covered
    partial steps go petrol first."""
    from pipeline.validate.replay import Run

    # one traversal of 100 m in 10 steps of 10 m, then one of 40 m starting with a wait
    rows = [{"t": float(31 + k), "segment_id": "a", "speed_ms": 10.0, "elec_wh": 1.0, "nox_mg": 1.0}
            for k in range(10)]
    rows += [{"t": float(41 + k), "segment_id": "b", "speed_ms": 0.0 if k < 2 else 10.0, "elec_wh": 0.5,
              "nox_mg": 1.0} for k in range(6)]
    ev = Run("t", "all_ev", 8, pd.DataFrame(rows), [], True, False, 0.0, 16.0)
    # a: pieces 0-3 electric (first 40 m), piece 4 at x = 0.6 (the step 40-50 m is 60 % covered);
    # b: its head piece electric (the wait and the first 4 m)
    pc = pd.DataFrame([("a", 0, j, 1.0 if j < 4 else (0.6 if j == 4 else 0.0)) for j in range(10)]
                      + [("b", 0, j, 1.0 if j == 0 else 0.0) for j in range(10)],
                      columns=["segment_id", "occ", "piece", "x"])
    got = hs.step_schedule(ev, pc, budget_kwh=1.0)
    assert got == {31.0, 32.0, 33.0, 34.0, 35.0, 41.0, 42.0}
    # 6 Wh of EV steps over a 5.5 Wh budget: the partial step (60 % covered) goes first, then the
    # fully covered ones stay (the bound's own pieces)
    tight = hs.step_schedule(ev, pc, budget_kwh=0.0055)
    assert tight == got - {35.0}
