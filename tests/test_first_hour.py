"""What a new user meets first: `kerb --help`, `kerb runs` in 80 columns, the report's answer
sentence and its checks in words (no NaN, no raw dict)."""

from __future__ import annotations

import io
import math
import re
from datetime import datetime, timedelta

from pipeline.validate.headline import check_sentences
from pipeline.validate.headline import headline as _headline


def headline(out):
    return _headline(out).replace("\u00a0", " ")


def test_help_reads_like_click(kerb):
    top = kerb("--help")
    assert top.returncode == 0
    assert "<bool>" not in top.stdout and "<str>" not in top.stdout
    assert re.search(r"--db\s+PATH", top.stdout) and "--json" in top.stdout and "KERB_DB" in top.stdout
    sub = kerb("network", "build", "--help").stdout
    assert "OSM_FILE" in sub and "{" not in sub.split("\n")[1]
    assert re.search(r"--max-segment-m\s+FLOAT", sub) and re.search(r"--no-sumo\s+Skip", sub)
    dens = kerb("ingest", "density", "--help").stdout
    assert "--from-osm" in dens and re.search(r"--osm\s+PATH", dens)


def test_runs_fit_80_columns_and_wide_shows_more():
    from rich.console import Console

    from cli import runs as runs_cli

    t0 = datetime(2026, 1, 5, 8, 0, 0)
    rows = [{"run_id": i, "stage": s, "started_at": t0, "ended_at": t0 + timedelta(seconds=12.5 * i),
             "status": "ok", "rows_in": 123456, "rows_out": 7654321, "params": '{"fingerprint": "' + "ab" * 30 + '"}',
             "message": "a long message " * 8} for i, s in enumerate(["ingest.density", "nightly.validate", "match"], 1)]
    con = Console(width=80, record=True, file=io.StringIO())
    runs_cli.render(rows, console=con)
    text = con.export_text()
    lines = [ln for ln in text.splitlines() if ln.strip()]
    assert max(len(ln) for ln in lines) <= 80
    assert len(lines) == 2 + len(rows), "one line per run: no cell wraps"
    assert "nightly.validate" in text and "7654321" in text and "08:00:37" in text
    assert "fingerprint" not in text
    wide = Console(width=200, record=True, file=io.StringIO())
    runs_cli.render(rows, wide=True, console=wide)
    wtext = wide.export_text()
    assert "fingerprint" in wtext and "a long message" in wtext and "37.5" in wtext


def _out(strategies: dict[str, float], overruns: int = 0, ref_zero: bool = False) -> dict:
    """A validate() result with the given mean exposure per strategy (10 trips)."""
    table = [{"strategy": s, "trips": 10, "overruns": overruns if s == "average" else 0, "max_overrun_kwh": 0.004,
              "exposure_nox_density": e} for s, e in strategies.items()]
    ref = strategies["none_opt"]

    def red(against):
        base = strategies[against]
        return [{"strategy": s, "trips": 0 if ref_zero else 10,
                 "median": None if ref_zero else 1 - e / base, "q25": None if ref_zero else 1 - e / base - 0.1,
                 "q75": None if ref_zero else min(1.0, 1 - e / base + 0.1)} for s, e in strategies.items()]

    return {"held_out_trips": 10, "budget_kwh": 0.22, "table": table, "reduction_vs_none_opt": red("none_opt"),
            "reduction_vs_depleting": red("depleting"), "_ref": ref}


def test_headline_uses_shipped_and_hindsight_when_present():
    s = headline(_out({"none_opt": 1000.0, "depleting": 800.0, "average": 500.0, "shipped": 600.0,
                       "hindsight": 200.0, "oracle": 300.0}))
    assert "shipped policy" in s and "hindsight bound" in s and "standing in" not in s
    assert "40 % against None-Opt" in s and "25 % against charge-depleting" in s
    assert "50 % of the reduction" in s          # (1000 - 600) / (1000 - 200)
    assert "kept the 0.22 kWh budget on all 10 trips" in s


def test_headline_share_is_the_median_over_trips():
    """With the bound's per-trip shares (kerb validate's hindsight_share_vs_none_opt), the sentence
    gives their median, the goal's figure, not the ratio of mean exposures (50 % here)."""
    out = _out({"none_opt": 1000.0, "depleting": 800.0, "shipped": 600.0, "hindsight": 200.0})
    out["hindsight_share_vs_none_opt"] = [{"strategy": "shipped", "median": 0.717, "q25": 0.672, "q75": 0.752},
                                          {"strategy": "hindsight", "median": 1.0, "q25": 1.0, "q75": 1.0}]
    s = headline(out)
    assert "a median 72 % per trip of the reduction the hindsight bound" in s and "IQR 67 % to 75 %" in s
    assert "50 % of the reduction" not in s


def test_headline_falls_back_and_says_which():
    s = headline(_out({"none_opt": 1000.0, "depleting": 900.0, "average": 400.0, "robust": 700.0, "oracle": 100.0},
                      overruns=2))
    assert "Average-Forecast (P1) (standing in for the shipped policy" in s
    assert "oracle" in s and "67 % of the reduction" in s      # (1000 - 400) / (1000 - 100)
    assert "overran the 0.22 kWh budget on 2 of 10 trips" in s
    worse = headline(_out({"none_opt": 1000.0, "depleting": 300.0, "average": 400.0}))
    assert "-33 % against charge-depleting (more exposure, not less)" in worse
    nobound = headline(_out({"none_opt": 1000.0, "depleting": 900.0, "average": 400.0, "oracle": 990.0}))
    assert "no bound on this run" in nobound and "% of the reduction" not in nobound
    zero = headline(_out({"none_opt": 0.0, "depleting": 0.0, "average": 0.0}, ref_zero=True))
    assert "cannot be measured" in zero and "nan" not in zero.lower()


def test_checks_read_as_sentences_without_nan_or_dicts():
    checks = {
        "ev_to_dense_segments": {"ev_share_dense": 1.0, "ev_share_sparse": 1.0, "spearman_density_x": math.nan,
                                 "holds": False},
        "average_spends_budget": {"median_used_over_budget": 0.56, "q25": 0.55, "q75": 0.57, "holds": False},
        "max_objective_below_average": {"average": 1.57, "max": 1.74, "average_kwh": 0.56, "max_kwh": 0.52,
                                        "holds": False, "why": "re-planned at every entry"},
        "robust_conservative_on_worst_route": {"route": "route:1", "average_kwh": 0.58, "robust_kwh": 0.56,
                                               "average_clean_air": 53.0, "robust_clean_air": 52.0, "holds": True},
        "something_new": {"a_value": 0.25, "other": math.nan, "holds": True},
    }
    out = [(n, h, t.replace("\u00a0", " ")) for n, h, t in check_sentences(checks)]
    assert [h for _, h, _ in out] == [False, False, False, True, True]
    for _, _, text in out:
        assert "nan" not in text.lower() and "{" not in text and text.endswith(".")
    assert "100 % of the metres on the denser half" in out[0][2]
    assert "median 56 % of the budget" in out[1][2] and "short of" in out[1][2]
    assert "a value 0.25" in out[4][2]
