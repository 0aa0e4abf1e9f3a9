"""Hostile inputs to the pedestrian-density readers, the SUMO FCD and Parquet GPS readers, and
``kerb network export --out``: each is one error line naming the file and the cause, or one
quarantine row for the line while the good rows go on (issue 14, "bounded reading everywhere").

Caps are made small for the block (pipeline.ingest.textio.limits) so the hostile files stay
small and the tests fast; ``python -m bench hostile`` runs the real caps on real sizes and
measures peak RSS.
"""

from __future__ import annotations

import gzip
import os

import numpy as np
import pytest

from tests.hostile import write_gzip_bomb, write_long_line, write_wide_header
from pipeline.db import connect
from pipeline.errors import InputFileError, KerbError
from pipeline.ingest.textio import limits
from tests.ingest_fixtures import drive, write_fcd

SMALL = {"max_decompressed_bytes": 8 << 20, "max_line_bytes": 64 << 10}
ENTITY_XML = (b'<?xml version="1.0"?>\n<!DOCTYPE meandata [<!ENTITY a "aaaaaaaaaa">'
              b'<!ENTITY b "&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;">]>\n'
              b'<meandata><interval begin="0" end="3600"><edge id="&b;" entered="1"/></interval></meandata>\n')
FOOTFALL = "Time,Grafton Street,Henry Street IN,Henry Street OUT\n" + "".join(
    f"0{d}/05/2023 {h:02d}:00,{10 + h},{h},{2 * h}\n" for d in (1, 2) for h in range(24))
LOCATIONS = "Counter Locations,Latitude,Longitude\n" + "".join(
    f"Counter {i},53.34{i},-6.26{i}\n" for i in range(40))


@pytest.fixture
def seg_con(tmp_path):
    """A real kerb database with three segments (the density CSV reader checks ids against them)."""
    con = connect(tmp_path / "k.duckdb")
    con.execute("INSERT INTO segments (segment_id, length_m) VALUES ('s1', 50), ('s2', 60), ('s3', 70)")
    yield con
    con.close()


def _fifo(tmp_path, name):
    p = tmp_path / name
    os.mkfifo(p)
    return p


def test_footfall_and_locations_readers_are_bounded(tmp_path):
    from pipeline.ingest.density.footfall import read_footfall, read_locations

    good = (tmp_path / "ok.csv")
    good.write_text(FOOTFALL)
    wide, bad = read_footfall(good)
    assert wide.shape == (48, 2) and bad == []
    with limits(**SMALL):
        wide, bad = read_footfall(write_long_line(tmp_path / "long.csv", FOOTFALL.encode(), 200 << 10))
        assert wide.shape == (48, 2)
        [(row, reason, _)] = bad
        assert row == 26 and "line longer than 65536 bytes" in reason
        with pytest.raises(InputFileError, match="more than 8388608 bytes after decompression"):
            read_footfall(write_gzip_bomb(tmp_path / "bomb.csv.gz", 20 << 20, b"Time,A\n01/05/2023 00:00,"))
        locs, bad = read_locations(write_long_line(tmp_path / "loc.csv", LOCATIONS.encode(), 200 << 10))
        assert len(locs) == 40 and len(bad) == 1 and "line longer" in bad[0][1]
    with pytest.raises(InputFileError, match=r"unreadable header: line longer than 1048576 bytes \(not read\)"):
        read_footfall(write_wide_header(tmp_path / "wide.csv"))  # 10^6 columns: 6.9 MB, over the line cap
    with limits(max_columns=8), pytest.raises(InputFileError, match=r"unreadable header: 10 fields \(at most 8\)"):
        read_locations(write_wide_header(tmp_path / "w10.csv", 10))
    for reader in (read_footfall, read_locations):
        with pytest.raises(InputFileError, match="a FIFO, not a regular file"):
            reader(_fifo(tmp_path, f"{reader.__name__}.csv"))
    # a row wider than the header is that row's quarantine row, not the file's failure
    (tmp_path / "extra.csv").write_text(FOOTFALL + "03/05/2023 00:00,1,2,3,4,5\n")
    wide, bad = read_footfall(tmp_path / "extra.csv")
    assert len(wide) == 48 and bad == [(50, "6 fields, the header has 4", "03/05/2023 00:00,1,2,3,4,5")]


def test_density_csv_reader_is_bounded(tmp_path, seg_con):
    from pipeline.ingest.density.stage import detect_format, from_csv, ingest_density

    text = "segment_id,hour,persons\n" + "".join(f"s{1 + i % 3},{i // 3},{i}.5\n" for i in range(60))
    with limits(**SMALL):
        f = write_long_line(tmp_path / "d.csv", text.encode(), 300 << 10)
        hourly, _, bad, facts = from_csv(seg_con, f)
        assert facts["readings"] == 60 and len(bad[f]) == 1
        assert bad[f][0][0] == 32 and "line longer than 65536 bytes" in bad[f][0][1]
        bomb = write_gzip_bomb(tmp_path / "d.csv.gz", 20 << 20, b"segment_id,hour,persons\ns1,1,")
        with pytest.raises(InputFileError, match="more than 8388608 bytes after decompression"):
            from_csv(seg_con, bomb)
    with pytest.raises(InputFileError, match="unreadable header: line longer than 1048576 bytes"):
        from_csv(seg_con, write_wide_header(tmp_path / "wide.csv"))
    with limits(max_columns=100), pytest.raises(InputFileError, match=r"unreadable header: 1000 fields \(at most 100\)"):
        from_csv(seg_con, write_wide_header(tmp_path / "w1000.csv", 1000))
    fifo = _fifo(tmp_path, "d.fifo")
    with pytest.raises(InputFileError, match="a FIFO, not a regular file"):
        detect_format(fifo)
    with pytest.raises(InputFileError, match="a FIFO, not a regular file"):
        ingest_density(seg_con, fifo, fmt="csv")  # refused at the checksum, before anything blocks
    with pytest.raises(InputFileError, match="is a folder"):
        ingest_density(seg_con, tmp_path, fmt="csv")


def test_edgedata_refuses_entities_depth_fifo_and_bombs(tmp_path):
    from pipeline.ingest.density.edgedata import read_edgedata

    ok = tmp_path / "ok.xml"
    ok.write_bytes(b'<meandata><interval begin="0" end="3600"><edge id="e1" entered="3" departed="1"/>'
                   b'</interval></meandata>\n')
    assert read_edgedata(ok)[["edge_id", "passed"]].values.tolist() == [["e1", 4.0]]
    with gzip.open(tmp_path / "ok.xml.gz", "wb") as g:  # the capped core gunzips it too
        g.write(ok.read_bytes())
    assert len(read_edgedata(tmp_path / "ok.xml.gz")) == 1
    (tmp_path / "ent.xml").write_bytes(ENTITY_XML)
    with pytest.raises(InputFileError, match="refused: DTDForbidden"):
        read_edgedata(tmp_path / "ent.xml")
    (tmp_path / "deep.xml").write_bytes(b"<a>" * 5000 + b"</a>" * 5000)
    with pytest.raises(InputFileError, match="nested deeper than 32"):
        read_edgedata(tmp_path / "deep.xml")
    with pytest.raises(InputFileError, match="a FIFO, not a regular file"):
        read_edgedata(_fifo(tmp_path, "e.xml"))
    bomb = write_gzip_bomb(tmp_path / "bomb.xml.gz", 20 << 20, b'<meandata><interval begin="0" end="1"><edge id="')
    with limits(**SMALL), pytest.raises(InputFileError, match="more than 8388608 bytes after decompression"):
        read_edgedata(bomb)
    # one <edge> line over the line cap: skipped and counted for quarantine, the other edges read
    long = tmp_path / "long.xml"
    long.write_bytes(b'<meandata>\n<interval begin="0" end="3600">\n<edge id="e1" entered="3"/>\n'
                     b'<edge id="e2" entered="' + b"7" * (200 << 10) + b'"/>\n<edge id="e3" entered="5"/>\n'
                     b'</interval>\n' + b"6" * (100 << 10) + b'\n<interval begin="3600" end="7200">\n'
                     b'<edge id="e4" entered="2"/>\n</interval>\n</meandata>\n')
    with limits(**SMALL):
        df = read_edgedata(long)
    assert df["edge_id"].tolist() == ["e1", "e3", "e4"] and df.attrs["lines_over_cap"] == 2


def test_osm_density_input_is_a_capped_regular_file(tmp_path, helsinki_pbf):
    from pipeline.ingest.density.osm import check_osm_bounds, read_places

    check_osm_bounds(helsinki_pbf)  # the real PBF passes
    with pytest.raises(InputFileError, match="a FIFO, not a regular file"):
        check_osm_bounds(_fifo(tmp_path, "x.osm"))
    ent = tmp_path / "ent.osm"
    ent.write_bytes(b'<?xml version="1.0"?>\n<!DOCTYPE osm [<!ENTITY a "x">]>\n<osm version="0.6">'
                    b'<node id="1" lat="60.1" lon="24.9"><tag k="shop" v="&a;"/></node></osm>\n')
    with pytest.raises(InputFileError, match="DTD or entity declaration"):
        read_places(ent)
    bomb = write_gzip_bomb(tmp_path / "bomb.osm.gz", 20 << 20, b'<osm version="0.6"><node id="1" lat="1" lon="')
    with limits(**SMALL), pytest.raises(InputFileError, match="more than 8388608 bytes after decompression"):
        read_places(bomb)
    with limits(max_decompressed_bytes=100_000), pytest.raises(InputFileError, match="over the per-file cap"):
        check_osm_bounds(helsinki_pbf)


def test_fcd_long_line_is_one_quarantine_row_entities_refused(tmp_path):
    from pipeline.ingest.gps.stage import ingest_gps

    t, lat, lon, sp = drive(40)
    f = write_fcd(tmp_path / "f.xml", {"v1": (lat, lon, sp)})
    lines = f.read_bytes().split(b"\n")
    k = next(i for i, ln in enumerate(lines) if b'<vehicle' in ln and b'time="20.00"' in lines[i - 1])
    lines[k] = b'        <vehicle id="v1" x="1" y="' + b"9" * (200 << 10) + b'"/>'
    j = next(i for i, ln in enumerate(lines) if b'time="31.00"' in ln)  # and one between two timesteps
    lines.insert(j, b"8" * (100 << 10))
    f.write_bytes(b"\n".join(lines))
    con = connect(tmp_path / "g.duckdb")
    try:
        with limits(**SMALL):
            out = ingest_gps(con, [f], fmt="fcd")
        assert out["rows_ok"] == 39 and out["rows_bad"] == 2
        q = con.execute("SELECT row_number, reason FROM quarantine ORDER BY row_number").fetchall()
        assert [r for r, _ in q] == [21, 32] and all("line longer than 65536 bytes" in w for _, w in q)
        (tmp_path / "ent.xml").write_bytes(ENTITY_XML.replace(b"meandata", b"fcd-export"))
        with pytest.raises(KerbError, match="refused: DTDForbidden"):
            ingest_gps(con, [tmp_path / "ent.xml"], fmt="fcd")
        one = tmp_path / "one.xml"  # the whole document on one line over the cap: the error names the cap
        one.write_bytes(f.read_bytes().replace(b"\n", b" "))
        with limits(**SMALL), pytest.raises(KerbError, match="line cap"):
            ingest_gps(con, [one], fmt="fcd")
    finally:
        con.close()


def test_parquet_schema_width_and_footer_checked_before_data(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    from pipeline.ingest.gps import read as gps
    from pipeline.ingest.gps.read import read_parquet

    t, lat, lon, sp = drive(20)
    ok = tmp_path / "ok.parquet"
    pq.write_table(pa.table({"time": t, "lat": lat, "lon": lon}), ok)
    assert sum(len(c.row_number) for c in read_parquet(ok)) == 20
    wide = tmp_path / "wide.parquet"
    pq.write_table(pa.table({f"c{i}": np.zeros(1) for i in range(300)}), wide)
    with limits(max_columns=200), pytest.raises(InputFileError, match=f"^{wide}: header has 300 columns"):
        list(read_parquet(wide))
    # detected as Parquet even when its first "line" is over the line cap (the magic is read as bytes)
    with limits(max_columns=200, max_line_bytes=1024), pytest.raises(InputFileError, match="header has 300 columns"):
        list(gps.read_gps(wide))
    old = gps.PARQUET_MAX_FOOTER
    gps.PARQUET_MAX_FOOTER = 1024
    try:
        with pytest.raises(InputFileError, match=r"Parquet footer is \d+ bytes \(at most 1024\)"):
            list(read_parquet(wide))
    finally:
        gps.PARQUET_MAX_FOOTER = old
    with pytest.raises(InputFileError, match="a FIFO, not a regular file"):
        list(read_parquet(_fifo(tmp_path, "p.parquet")))
    (tmp_path / "cut.parquet").write_bytes(ok.read_bytes()[:-3])
    with pytest.raises(InputFileError, match="no PAR1 magic"):
        list(read_parquet(tmp_path / "cut.parquet"))
    with limits(max_decompressed_bytes=100), pytest.raises(InputFileError, match="over the per-file cap"):
        list(read_parquet(ok))


def test_network_export_out_refuses_database_symlink_fifo(helsinki_network_copy, tmp_path, kerb):
    db = helsinki_network_copy
    before = (db.stat().st_size, db.stat().st_mtime_ns)
    victim, link, fifo = tmp_path / "victim.txt", tmp_path / "link.parquet", _fifo(tmp_path, "out.fifo")
    victim.write_text("precious\n")
    link.symlink_to(victim)
    for target, why in ((db, "is the database"), (link, "is a symlink"), (fifo, "is a FIFO")):
        cp = kerb("network", "export", "--out", str(target), db=db)
        assert cp.returncode != 0 and "Traceback" not in cp.stderr, cp.stderr
        assert why in cp.stderr and len(cp.stderr.strip().splitlines()) == 1, cp.stderr
    assert (db.stat().st_size, db.stat().st_mtime_ns) == before
    assert victim.read_text() == "precious\n" and link.is_symlink() and fifo.is_fifo()
    out = tmp_path / "segs.parquet"
    cp = kerb("--json", "network", "export", "--out", str(out), db=db)
    assert cp.returncode == 0, cp.stderr
    assert out.is_file() and not out.is_symlink() and out.read_bytes()[:4] == b"PAR1"
    import geopandas as gpd

    con = connect(db, read_only=True)
    n = con.execute("SELECT count(*) FROM segments").fetchone()[0]
    con.close()
    assert len(gpd.read_parquet(out)) == n > 0
    assert [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")] == []  # no temp file left behind
