"""The online matcher where the car comes onto the plan from a road the export does not hold:
a far candidate is let go once a near one appears."""

from __future__ import annotations

import pytest


def _geometry(lines_xy: dict[str, list[tuple[float, float]]], succ: dict[str, list[str]]):
    """A geometry section written and read as the export does, from local metres about (53.35, -6.26)."""
    from pipeline.car.geometry import decode, encode_lines, local_frame

    lat0, lon0 = 53.35, -6.26
    proj = local_frame(lat0, lon0)
    kx, ky = proj(lat0, lon0 + 1.0)[0], proj(lat0 + 1.0, lon0)[1]
    ids = list(lines_xy)
    wgs = [[(lon0 + x / kx, lat0 + y / ky) for x, y in lines_xy[s]] for s in ids]
    geo = decode(encode_lines(ids, wgs, succ))
    # The section's own frame is centred on what it covers: the car projects its fixes into it.
    return geo, lambda x, y: geo.to_local(lat0 + y / ky, lon0 + x / kx)


@pytest.fixture
def roads():
    # A: a road 45 m south of the car's; B starts where the car joins the plan (no way from A to B).
    return _geometry({"A": [(0.0, 0.0), (400.0, 0.0)], "B": [(100.0, 45.0), (400.0, 45.0)]}, {})


def test_a_far_lock_is_let_go_for_a_near_candidate(roads):
    from pipeline.car.matcher import OnlineMatcher

    geo, at = roads
    m = OnlineMatcher(geo)
    got = []
    for k, x in enumerate(range(30, 300, 8)):  # 8 m/s along y = 45 from x = 30
        st = m.step(float(k), *at(float(x), 45.0))
        got.append((x, geo.ids[st.segment] if st.segment is not None else None))
    on_b = [x for x, s in got if s == "B" and x >= 100]
    assert got[0][1] == "A"  # the only candidate within 50 m at first
    # Once on B (1 m off it, A 45 m off) the head is B, though no way of the section leads there.
    assert all(s == "B" for x, s in got if x >= 110), got
    assert on_b and min(on_b) <= 110
