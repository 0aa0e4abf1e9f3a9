"""Validation stage on the real Helsinki network: a simulated driver's history (SUMO), its
true segment sequences standing in for matched trips, held-out trips replayed in libsumo with
walkers under every strategy, the tables, the figures and the HTML report (rendered in
headless Chromium when it is installed).

Figures and screenshots go to the session's temporary folder (``report_dir``; pytest keeps the
last three sessions' under its basetemp) for a person to look at. SUMO-heavy: marked ``slow``.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from tests.history import BUDGET, simulated_history
from tests.support import run_kerb

pytestmark = pytest.mark.slow

@pytest.fixture(scope="module")
def report_dir(tmp_path_factory) -> Path:
    """Where the validation writes its report, figures and screenshots."""
    return tmp_path_factory.mktemp("test_validate_report")


@pytest.fixture(scope="module")
def validated(helsinki_network, tmp_path_factory, report_dir):
    tmp = tmp_path_factory.mktemp("validate")
    db = tmp / "kerb.duckdb"
    shutil.copyfile(helsinki_network, db)
    simulated_history(db, tmp)
    cp = run_kerb("validate", "--trips", "3", "--report", str(report_dir), "--budget-kwh", str(BUDGET), "--guard", "--json",
                  db=db)
    assert cp.returncode == 0, cp.stderr
    return db, json.loads(cp.stdout)


def test_every_strategy_replayed_and_stored(validated):
    from pipeline.db import connect
    from pipeline.validate.strategies import STRATEGIES

    db, res = validated
    assert res["held_out_trips"] == 3 and res["training_trips"] == 7
    assert res["runs_failed"] == 0 and res["runs_not_arrived"] == 0
    con = connect(db, read_only=True)
    rows = con.execute("SELECT strategy, count(*) FROM validation WHERE trip_id NOT LIKE 'route:%' "
                       "GROUP BY 1").fetchall()
    from pipeline.validate import hindsight as hs

    assert dict(rows) == {s: 3 for s in [*STRATEGIES, hs.BOUND, *hs.RUNS]}
    # Per-segment rows add up to the per-run energy.
    chk = con.execute("""SELECT max(abs(v.energy_used_kwh - s.e)) FROM validation v JOIN
        (SELECT trip_id, strategy, sum(elec_kwh) e FROM validation_segments GROUP BY 1, 2) s USING (trip_id, strategy)""").fetchone()[0]
    assert chk < 1e-9
    run = con.execute("SELECT status, rows_in FROM runs WHERE stage = 'validate'").fetchall()
    assert run == [("ok", 3)]


def test_budget_and_fractions(validated):
    from pipeline.db import connect

    db, res = validated
    con = connect(db, read_only=True)
    v = con.execute("SELECT strategy, energy_used_kwh, nox_g FROM validation WHERE trip_id NOT LIKE 'route:%'").df()
    # With the budget guard no strategy spends more than a step's energy over the budget, and
    # Robust (P2, max ē) stays within it; charge-depleting spends it (the guard ends it).
    assert res["overruns"]["robust"] == 0
    # (the hindsight bound's replayed x runs unguarded: its overrun is the bound's execution loss)
    assert all(r["max_overrun_kwh"] < 0.005 for r in res["table"] if r["strategy"] != "hindsight_replay")
    dep = v[v["strategy"] == "depleting"]["energy_used_kwh"]
    assert (dep > 0.8 * BUDGET).all() and res["guard_cuts"]["depleting"] >= 1
    # Planned fractions are fractions, and an x in (0, 1) shows up as part-electric metres.
    seg = con.execute("SELECT x, ev_m, length_m FROM validation_segments").df()
    assert seg["x"].between(0, 1).all()
    part = seg[(seg["x"] > 0.2) & (seg["x"] < 0.8) & (seg["length_m"] > 30)]
    if len(part):
        share = part["ev_m"] / part["length_m"]
        assert ((share > 0.05) & (share < 0.98)).mean() > 0.5
    # Petrol metres emit NOx; an all-electric run would emit none.
    assert (v[v["strategy"] == "none_opt"]["nox_g"] > 0).all()


def test_no_exhaust_on_electric_pieces(validated):
    from pipeline.db import connect

    db, _ = validated
    con = connect(db, read_only=True)
    # Segments planned fully electric, before the budget guard (if it did) switched to petrol.
    full = con.execute("""SELECT sum(s.nox_mg), count(*) FROM validation_segments s JOIN validation v
        USING (vehicle_id, trip_id, strategy)
        WHERE s.x >= 1 AND s.length_m > 5 AND (v.guard_cut_t IS NULL OR s.t_exit < v.guard_cut_t)""").fetchone()
    assert full[1] > 0 and full[0] == pytest.approx(0.0, abs=1e-6)


def test_report_files(validated, report_dir):
    _, res = validated
    page = Path(res["report"])
    assert page.exists()
    text = page.read_text()
    for name in ("new_result1_density_vs_ev.png", "new_result2_soc.png", "new_result3_objective.png",
                 "new_result4_clean_air.png", "new_result5_robust_soc.png", "new_result6_routes.png", "map.png"):
        assert (report_dir / name).stat().st_size > 5000, name
    assert text.count("data:image/png;base64,") >= 7
    # Offline: nothing loaded from elsewhere (Leaflet is inlined; its comments may name URLs).
    import re

    assert not re.search(r'(src\s*=\s*(&quot;|")|url\(|&lt;link[^&]*href=&quot;)https?://', text)
    assert "srcdoc=" in text


def test_report_renders_in_chromium(validated, report_dir):
    from tests.chromium import render

    _, res = validated
    shot, errors = render(Path(res["report"]), report_dir / "screenshot_report.png")
    assert shot.stat().st_size > 20000
    assert errors == [], errors
    map_shot, map_errors = render(report_dir / "map.html", report_dir / "screenshot_map.png", size="1200,800")
    assert map_shot.stat().st_size > 10000
    assert map_errors == [], map_errors


def test_bad_input(validated, tmp_path):
    db, _ = validated
    cp = run_kerb("validate", "--budget-kwh", "0", db=db)
    assert cp.returncode == 2 and "budget" in cp.stderr and "Traceback" not in cp.stderr
    cp = run_kerb("validate", "--vehicle", "nobody", db=db)
    assert cp.returncode == 2 and "nobody" in cp.stderr


def test_hindsight_bound_is_the_ceiling(validated):
    """The bound (true route, realised energies and exhaust) spends at most the budget and no
    strategy's exposure is below it on the same trip — in the realised linear model every plan
    is feasible for it, so it is exact there (the breakdown's E_3 >= E_H), and the replays too."""
    from pipeline.db import connect

    db, res = validated
    con = connect(db, read_only=True)
    v = con.execute("SELECT trip_id, strategy, energy_used_kwh, exposure_nox_density FROM validation "
                    "WHERE trip_id NOT LIKE 'route:%'").df()
    top = v[v["strategy"] == "hindsight"].set_index("trip_id")
    assert len(top) == 3 and (top["energy_used_kwh"] <= BUDGET + 1e-9).all()
    pol = v[~v["strategy"].isin(["hindsight", "all_ev", "all_petrol", "hindsight_replay"])]
    for r in pol.itertuples():
        assert r.exposure_nox_density >= top.loc[r.trip_id, "exposure_nox_density"] - 1e-6, (r.trip_id, r.strategy)
    # The bound driven step by step on the trip's one trajectory: within the budget, and its
    # pieces rounded to whole steps put it near the computed bound (either side; on these short
    # Helsinki trips a piece is ~10 m, about one step, so one trip may be off by some per cent).
    # Since the replay departs where the trip's first segment starts (issue #13: not at the start
    # of its SUMO edge), the departure steps land on that scored segment: measured 3.0, 5.1 and
    # 1.7 % on the three trips, the largest per-segment difference at the first segment on two.
    rep = v[v["strategy"] == "hindsight_replay"].set_index("trip_id")
    assert len(rep) == 3 and (rep["energy_used_kwh"] <= BUDGET + 1e-3).all()
    gap = (rep["exposure_nox_density"] - top["exposure_nox_density"]).abs() / top["exposure_nox_density"]
    assert gap.median() < 0.04 and (gap < 0.15).all(), gap
    per = pd.DataFrame(res["breakdown_trips"])
    assert len(per) and (per["E_3"] >= per["E_H"] - 1e-6).all()


def test_split_adds_up(validated):
    """Share of the bound captured + the four parts = 1 on every trip; the table's means too."""
    from pipeline.validate.breakdown import PARTS

    _, res = validated
    per = pd.DataFrame(res["breakdown_trips"])
    assert (per["share"] + per[list(PARTS)].sum(axis=1)).sub(1.0).abs().max() < 1e-9
    assert np.allclose((per["gap"] / per["ref_gain"]), per[list(PARTS)].sum(axis=1))
    for r in res["breakdown"]:
        assert r["share_mean"] + sum(r[f"{p}_mean"] for p in PARTS) == pytest.approx(1.0)
    shares = {r["strategy"]: r for r in res["hindsight_share_vs_none_opt"]}
    assert shares["hindsight"]["median"] == pytest.approx(1.0) and shares["none_opt"]["median"] == 0.0


def test_all_ev_and_all_petrol_pieces_are_stored(validated):
    """validation_pieces: ten pieces per traversal of every held-out trip's all-electric and
    all-petrol runs, adding up to the traversal's row in validation_segments; both runs drive the
    same trajectory, so their pieces are the same stretches of road (an offline evaluator
    composes any policy from them)."""
    from pipeline.db import connect

    db, _ = validated
    con = connect(db, read_only=True)
    pc = con.execute("SELECT * FROM validation_pieces").df()
    seg = con.execute("SELECT * FROM validation_segments WHERE strategy IN ('all_ev', 'all_petrol')").df()
    assert set(pc["strategy"]) == {"all_ev", "all_petrol"} and pc["trip_id"].nunique() == 3
    assert (pc.groupby(["trip_id", "strategy", "seq"])["piece"].nunique() == 10).all()
    tot = pc.groupby(["trip_id", "strategy", "seq", "segment_id"])[
        ["length_m", "elec_kwh", "nox_mg", "exposure_nox_sumo", "exposure_nox_density"]].sum().reset_index()
    m = tot.merge(seg, on=["trip_id", "strategy", "seq", "segment_id"], suffixes=("_pc", ""))
    assert len(m) == len(tot) == len(seg)
    for c in ("length_m", "elec_kwh", "nox_mg", "exposure_nox_sumo", "exposure_nox_density"):
        assert np.allclose(m[f"{c}_pc"], m[c], rtol=1e-9, atol=1e-9), c
    ev = pc[pc["strategy"] == "all_ev"].set_index(["trip_id", "seq", "piece"]).sort_index()
    pe = pc[pc["strategy"] == "all_petrol"].set_index(["trip_id", "seq", "piece"]).sort_index()
    assert ev.index.equals(pe.index) and (ev["segment_id"] == pe["segment_id"]).all()
    assert np.allclose(ev["length_m"], pe["length_m"]) and np.allclose(ev["person_s"], pe["person_s"])
    assert ev["nox_mg"].sum() == 0 and pe["nox_mg"].sum() > 0 and ev["elec_kwh"].sum() > 0
