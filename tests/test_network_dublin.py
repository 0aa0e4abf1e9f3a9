"""The network of real Dublin (../shared): the figures issue #2 asks for, in one build."""

from __future__ import annotations

import pytest

from tests.support import shared_path

pytestmark = pytest.mark.shared


def test_dublin_network_figures(tmp_path):
    from pipeline.db import connect
    from pipeline.network import build_network

    pbf = shared_path("data", "dublin", "dublin.osm.pbf")
    con = connect(tmp_path / "dublin.duckdb")
    try:
        info = build_network(con, pbf, max_segment_m=100.0)
        assert info["segments"] > 5000 and info["total_km"] > 300
        assert info["max_segment_length_m"] <= 100.0 + 1e-3
        assert abs(info["length_vs_graph_pct"]) < 0.1
        assert info["share_with_successor"] >= 0.99
        assert info["sumo_coverage"] >= 0.95
        # every drivable class is mapped onto SUMO, not only the big roads
        worst = con.execute(
            "SELECT min(cov) FROM (SELECT s.highway, sum(coalesce(x.o, 0)) / sum(s.length_m) AS cov "
            "FROM segments s LEFT JOIN (SELECT segment_id, sum(overlap_m) o FROM segment_sumo GROUP BY 1) x "
            "USING (segment_id) GROUP BY 1 HAVING sum(s.length_m) > 5000)"
        ).fetchone()[0]
        assert worst > 0.9
    finally:
        con.close()
