"""Held-out evaluation of both route models on a synthetic habitual driver."""

from __future__ import annotations

import random
from datetime import datetime, timedelta, timezone

import pytest

from pipeline.constructs.route import DrivenTrip
from pipeline.mine.evaluate import evaluate_models


def habitual_trips(n: int, seed: int = 0) -> list[DrivenTrip]:
    """Four routes from home sharing their first segments (shares 0.4/0.3/0.2/0.1), 5 % one-offs."""
    rng = random.Random(seed)
    trunk = [f"h{i}" for i in range(6)]
    branches = [trunk + [f"a{i}" for i in range(12)],
                trunk + [f"a{i}" for i in range(4)] + [f"b{i}" for i in range(10)],
                trunk[:3] + [f"c{i}" for i in range(15)],
                trunk + [f"d{i}" for i in range(8)]]
    t0 = datetime(2026, 1, 5, tzinfo=timezone.utc)
    out = []
    for k in range(n):
        if rng.random() < 0.05:
            segs = trunk[:2] + [f"x{k}_{i}" for i in range(rng.randint(3, 8))]
        else:
            segs = rng.choices(branches, weights=[0.4, 0.3, 0.2, 0.1])[0]
        out.append(DrivenTrip("v", f"t{k}", 0, list(segs), t0 + timedelta(hours=12 * k), None))
    return out


def test_evaluation_split_by_time_both_models():
    res = evaluate_models(habitual_trips(120), test_share=0.25)
    assert res["test_trips"] == 30 and res["train_trips"] == 90
    rows = res["rows"]
    assert [r["trips_seen"] for r in rows] == [1, 2, 4, 8, 16, 32, 64, 90]
    last = rows[-1]
    for m in ("routes", "markov"):
        # Most positions are inside a route (one way on); the branch points cost some.
        assert last[f"top1_{m}"] > 0.85
        assert 0 <= last[f"brier_{m}"] < 0.15 and last[f"logloss_{m}"] > 0
        assert rows[0][f"brier_{m}"] > last[f"brier_{m}"]  # learning from more trips helps
    # Few long routes that never merge again: here the route store is the smaller one.
    assert 0 < last["routes_bytes"] < last["markov_bytes"]
    assert res["consistency"]["p_out_of_range"] == 0 and res["consistency"]["origin_not_one"] == 0
    assert res["consistency"]["p_sets_checked"] > 0


def test_evaluation_needs_history():
    with pytest.raises(ValueError):
        evaluate_models(habitual_trips(1))
