"""Real GPS tracks with hand-checked routes (Kubicka et al.) replayed as NMEA through the car's
reader and online matcher: agreement with kerb's offline HMM and length precision/recall against
the truth. One small track here (test time); all 20 in ``python -m bench car``."""

from __future__ import annotations

import pytest

from tests.support import shared_path


@pytest.mark.parametrize("track", ["00000005"])
def test_online_matching_on_a_real_track(track, tmp_path):
    from tests.kubicka import kubicka_track

    r = kubicka_track(shared_path("data", "kubicka", track), tmp_path)
    assert r["fixes"] > 300 and r["nmea_skipped"] == 0
    assert r["located"] >= 0.97
    assert r["agree_lag"] >= 0.95 and r["agree_head"] >= 0.9
    assert r["precision_lag"] >= 0.9 and r["recall_lag"] >= 0.95
