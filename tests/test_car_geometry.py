"""The export's geometry section on the real Helsinki network: round trip, successors, bounded
decoding of damaged or hostile sections."""

from __future__ import annotations

import math
import zlib

import pytest


@pytest.fixture(scope="module")
def section(helsinki_network):
    from pipeline.db import connect

    con = connect(helsinki_network, read_only=True)
    try:
        ids = [r[0] for r in con.execute("SELECT segment_id FROM segments ORDER BY segment_id LIMIT 300").fetchall()]
        from pipeline.car.geometry import encode

        data = encode(con, ids)
        wanted = set(ids) | {b for a, b in con.execute("SELECT segment_id, next_segment_id FROM segment_successors")
                             .fetchall() if a in set(ids)}
        rows = {s: (g, ln) for s, g, ln in con.execute(
            "SELECT segment_id, geometry, length_m FROM segments").fetchall() if s in wanted}
        succ = con.execute("SELECT segment_id, next_segment_id FROM segment_successors").fetchall()
    finally:
        con.close()
    return data, ids, wanted, rows, succ


def test_round_trip(section):
    import shapely

    from pipeline.car.geometry import decode

    data, ids, wanted, rows, succ = section
    geo = decode(data)
    assert set(geo.ids) == wanted and len(geo) > len(ids)  # the successors came along
    worst, total, total_db = 0.0, 0.0, 0.0
    for i, s in enumerate(geo.ids):
        g, length_m = rows[s]
        pts = shapely.get_coordinates(shapely.from_wkb(bytes(g)))
        assert len(pts) == len(geo.lines[i])
        for (lon, lat), (x, y) in zip(pts, geo.lines[i]):
            ex, ey = geo.to_local(lat, lon)
            worst = max(worst, math.hypot(ex - x, ey - y))
        # Quantised vertices make a polyline of many short pieces a little longer or shorter.
        assert geo.length[i] == pytest.approx(length_m, rel=0.02, abs=1.5)
        total, total_db = total + geo.length[i], total_db + length_m
    assert total == pytest.approx(total_db, rel=0.005)
    assert worst <= geo.quantum_m / math.sqrt(2) + 1e-9
    # Every successor pair inside the section survives, and nothing else.
    inside = {(a, b) for a, b in succ if a in wanted and b in wanted}
    got = {(geo.ids[i], geo.ids[j]) for i, nx in enumerate(geo.succ) for j in nx}
    assert got == inside
    la, lo = geo.to_wgs84(*geo.to_local(60.17, 24.94))
    assert la == pytest.approx(60.17, abs=1e-9) and lo == pytest.approx(24.94, abs=1e-9)
    assert len(data) / len(geo) < 40  # bytes per segment


def test_damaged_and_hostile_sections(section):
    from pipeline.car.geometry import GeometryError, decode

    data = section[0]
    raw = zlib.decompress(data)
    cases = {"truncated": zlib.compress(raw[: len(raw) // 2]), "does not decompress": data[: len(data) // 2],
             "bad magic": zlib.compress(b"XGEO" + raw[4:]), "version": zlib.compress(raw[:4] + b"\x09" + raw[5:]),
             "trailing": zlib.compress(raw + b"\x00"),
             "inflates past": zlib.compress(b"\x00" * (17 << 20))}
    for what, blob in cases.items():
        with pytest.raises(GeometryError):
            decode(blob)


def test_no_geometry_no_section(tmp_path):
    """A synthetic network without geometry (the planner's benchmarks) exports without a section."""
    from pipeline.car.geometry import encode
    from pipeline.db import connect

    con = connect(tmp_path / "k.duckdb")
    con.execute("INSERT INTO segments (segment_id, length_m) VALUES ('s1', 10), ('s2', 20)")
    assert encode(con, ["s1", "s2"]) == b""
    con.close()
