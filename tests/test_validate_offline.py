"""The offline composition of a policy (:mod:`pipeline.validate.offline`, used by
``python -m bench policy_lab``): a traversal's energy and exposure mixed by x between its all-electric and all-petrol replays, under the car's guard."""

from __future__ import annotations

import pandas as pd
import pytest

from pipeline.validate.offline import LabTrip, drive, score


def trip() -> LabTrip:
    trav = pd.DataFrame({"segment_id": ["a", "b", "b", "c"], "occ": [0, 0, 1, 0], "seq": [0, 1, 2, 3],
                         "length_m_e": [100.0, 50.0, 50.0, 0.2], "elec_kwh_e": [0.10, 0.08, 0.08, 0.01],
                         "elec_kwh_p": [0.0, 0.01, 0.0, 0.0], "exposure_nox_density_e": [0.0, 1.0, 0.0, 0.0],
                         "exposure_nox_density_p": [40.0, 21.0, 30.0, 5.0], "density": [1.0, 1.0, 1.0, 1.0]})
    return LabTrip("t", 8, trav)


def fixed(xs, seen):
    def new_trip():
        it = iter(xs)

        def decide(seg, prefix, left, hour):
            seen.append((seg, list(prefix), round(left, 6), hour))
            return next(it)
        return decide
    return new_trip


def test_composition_guard_and_prefix():
    seen = []
    out = drive(trip(), fixed([1.0, 0.5, 1.0, 1.0], seen), budget_kwh=0.2)
    # a: all electric (0.10); b: half of its 0.07 extra on 0.01 petrol draw; b again: the guard
    # cuts x to the 0.055 kWh left of 0.08; c: 0.2 m electric is under half a metre, so petrol
    assert out["energy_used_kwh"] == pytest.approx(0.2)
    assert out["exposure_nox_density"] == pytest.approx(0.0 + (21 - 0.5 * 20) + 30 * (1 - 0.055 / 0.08) + 5)
    assert out["guard_cut"] and out["overrun_kwh"] == 0.0
    # the prefix does not repeat a segment driven twice in a row; energy left is what the car sees
    assert [p for _, p, _, _ in seen] == [["a"], ["a", "b"], ["a", "b"], ["a", "b", "c"]]
    assert [e for _, _, e, _ in seen] == [0.2, 0.1, 0.055, 0.0] and seen[0][3] == 8
    unguarded = drive(trip(), fixed([1.0, 0.5, 1.0, 1.0], []), budget_kwh=0.2, guard=False)
    assert unguarded["overrun_kwh"] == pytest.approx(0.025)


def test_score_reports_validate_columns():
    rows = pd.DataFrame({"trip_id": ["t", "t", "t"], "strategy": ["none_opt", "p", "hindsight"],
                         "energy_used_kwh": [0.2, 0.21, 0.2], "exposure_nox_density": [100.0, 60.0, 20.0],
                         "overrun_kwh": [0.0, 0.01, 0.0]})
    s = score(rows, 0.2).set_index("strategy")
    assert s.loc["p", "red_vs_none_opt"] == pytest.approx(0.4) and s.loc["p", "share_hindsight"] == pytest.approx(0.5)
    assert s.loc["p", "over_1wh"] == 1 and s.loc["none_opt", "over_1wh"] == 0


def step_trip() -> "StepTrip":
    import numpy as np

    from pipeline.validate.offline import StepTrip

    # a: 10 m with a stop in the middle (steps 1-2 standing); b: 10 m at 5 m/s
    speed = np.array([5.0, 0.0, 0.0, 5.0, 5.0, 5.0])
    return StepTrip("t", 8, ["a", "a", "a", "a", "b", "b"], speed, speed.copy(),
                    cost=np.array([0.01, 0.009, 0.009, 0.01, 0.01, 0.01]), base=np.zeros(6),
                    gain=np.array([1.0, 0.0, 0.0, 2.0, 4.0, 4.0]), expo_p=11.0)


def test_steps_head_first_speed_rule_and_guard():
    from pipeline.validate.offline import drive_steps

    seen = []
    # a whole, b's first half (5 m): a's last step ends at b, already electric
    out = drive_steps(step_trip(), fixed([1.0, 0.5], seen), budget_kwh=1.0)
    assert out["energy_used_kwh"] == pytest.approx(0.048) and out["exposure_nox_density"] == pytest.approx(4.0)
    assert [p for _, p, _, _ in seen] == [["a"], ["a", "b"]]
    assert seen[1][2] == pytest.approx(1.0 - 0.038)  # b decided one step early, at a's last step
    # petrol while the last step's speed is under 1 m/s: the second standing step and the start
    out = drive_steps(step_trip(), fixed([1.0, 0.5], []), budget_kwh=1.0, min_speed_ms=1.0)
    assert out["energy_used_kwh"] == pytest.approx(0.029) and out["exposure_nox_density"] == pytest.approx(6.0)
    # the replay's guard: petrol from the step where energy used + the largest step reaches the budget
    out = drive_steps(step_trip(), fixed([1.0, 0.5], []), budget_kwh=0.025, min_speed_ms=1.0)
    assert out["guard_cut"] and out["energy_used_kwh"] == pytest.approx(0.019)
    assert out["exposure_nox_density"] == pytest.approx(10.0) and out["overrun_kwh"] == 0.0


def test_best_window_places_a_partial_stretch_where_it_pays_most():
    from pipeline.validate.offline import best_window, drive_steps

    t = step_trip()
    # b (steps 4-5, 5 m each): both halves avoid as much for the same energy, so the head stays;
    # make the second half pay more and the window moves there
    assert best_window(t, 4, 6, 0.5, 10.0) == 0.0
    t.gain[5] = 8.0
    assert 0.0 < best_window(t, 4, 6, 0.5, 10.0) <= 5.0  # the first start whose window holds only step 5
    out = drive_steps(t, fixed([0.0, 0.5], []), budget_kwh=1.0, window=best_window)
    assert out["energy_used_kwh"] == pytest.approx(0.01) and out["exposure_nox_density"] == pytest.approx(t.expo_p - 8.0)


def test_per_traversal_bound_under_the_speed_rule():
    from pipeline.validate.offline import per_traversal_bound

    # budget 0.02: without the rule a costs 0.038 for 3 (ratio 79), b 0.02 for 8 (400): b whole,
    # nothing of a; with it a's standing step 2 and its start (step 3) drop out: 0.019 for 1
    assert per_traversal_bound(step_trip(), 0.02)["exposure_nox_density"] == pytest.approx(11.0 - 8.0)
    b = per_traversal_bound(step_trip(), 0.039, min_speed_ms=1.0)
    assert b["energy_used_kwh"] == pytest.approx(0.039) and b["exposure_nox_density"] == pytest.approx(11.0 - 9.0)
