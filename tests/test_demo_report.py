"""The demo's report says something: ≥ 10 held-out trips with pedestrians where the car drives,
every strategy with exhaust and exposure (non-zero, different), and a first screen that opens
with the answer and the per-trip chart (screenshot with headless Chromium).

Slow (the demo chain on Helsinki with SUMO): ``KERB_SLOW=1``. The PNG is written to
``tmp_path/first_screen.png`` (``--basetemp DIR`` to keep it).
"""

from __future__ import annotations

import html
import re

import duckdb
import numpy as np
import pytest

from pipeline.nightly.demo import VALIDATE_TRIPS, answer_and_table, build_demo
from tests.chromium import render

pytestmark = pytest.mark.slow


def test_demo_report_opens_with_the_answer(tmp_path):
    root, db = tmp_path / "demo", tmp_path / "kerb.duckdb"
    # 2 x VALIDATE_TRIPS trips: the newest half is held out (the demo itself simulates 40).
    out = build_demo(root, db, trips=2 * VALIDATE_TRIPS, days=6)
    with duckdb.connect(str(db), read_only=True) as con:
        v = con.execute("SELECT * FROM validation WHERE trip_id NOT LIKE 'route:%'").df()
        src = con.execute("SELECT DISTINCT source FROM pedestrian_density").fetchall()
    assert src == [("osm",)], "the demo's d_s is the OpenStreetMap proxy"
    assert v["trip_id"].nunique() >= 10
    assert np.allclose(v["budget_kwh"], 0.22)
    per = v.groupby("strategy")[["nox_g", "exposure_nox_density", "exposure_nox_sumo"]].sum()
    # all_ev is the hindsight bound's all-electric replay: zero exhaust by construction.
    assert per.loc["all_ev", "nox_g"] == 0
    per = per.drop(index="all_ev")
    assert (per["nox_g"] > 0).all() and (per["exposure_nox_density"] > 0).all(), per
    assert (per["exposure_nox_sumo"] > 0).sum() >= len(per) - 1, "SUMO's walkers are where the car drives"
    assert per["exposure_nox_density"].round(3).nunique() == len(per), "strategies differ"

    page = root / "reports" / "demo1" / "report.html"
    text = page.read_text()
    body = re.sub(r'src="data:image/png;base64,[^"]*"', "", text.split("<iframe", 1)[0])
    answer = html.unescape(re.search(r'<p id="answer"[^>]*>(.*?)</p>', body, re.S).group(1))
    assert re.search(r"On \d+ held-out trips", answer) and "None-Opt" in answer and "kWh budget" in answer
    assert body.index('id="answer"') < body.index('id="per-trip"') < body.index("How this was measured")
    visible = re.sub(r"<[^>]+>", " ", body)
    assert not re.search(r"\bnan\b", visible, re.I) and '{"' not in visible, "no NaN, no raw dict"
    sentence, table = answer_and_table(db)
    assert sentence == answer and "None-Opt" in table

    png, errors = render(page, tmp_path / "first_screen.png", size="1280,800")
    import matplotlib.image as mpimg

    img = mpimg.imread(png)
    assert img.shape[:2] == (800, 1280)
    assert float(np.std(img[:, :, :3])) > 0.05, "the first screen is not blank"
    assert not [e for e in errors if "ERROR" in e], errors
    assert out["steps"]["validate"] != "skipped"
