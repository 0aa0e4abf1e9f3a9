"""Property-based tests (hypothesis): malformed rows and files thrown at every ingest reader.

Properties: no crash (a whole-file problem is a KerbError, nothing else escapes); every bad
row lands in quarantine with a reason; every good row is kept; rows_ok + rows_bad equals
the rows read. Readers run on in-memory files; ``KERB_FUZZ_EXAMPLES`` scales the number of
cases (the nightly fuzz run sets it to 10,000+).
"""

from __future__ import annotations

import io
import os
import string

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pipeline.db import connect
from pipeline.errors import KerbError
from pipeline.ingest.gps.read import read_gps
from pipeline.ingest.gps.stage import load_gps_file
from pipeline.ingest.obd.pid_expr import Equation, EquationError, compile_equation
from tests.ingest_fixtures import TEST_DBC, TEST_MAP, VED_HEADER, iso

N = int(os.environ.get("KERB_FUZZ_EXAMPLES", "100"))
FUZZ = settings(max_examples=N, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)
CASES: dict[str, int] = {}


def _count(name):
    CASES[name] = CASES.get(name, 0) + 1


@pytest.fixture(scope="module")
def con():
    c = connect(":memory:")
    yield c
    print("\nhypothesis cases run: " + ", ".join(f"{k} {v}" for k, v in sorted(CASES.items()))
          + f" (total {sum(CASES.values())})")
    c.close()


_text = st.text(alphabet=string.ascii_letters + string.digits + " .:-+_/TZe", max_size=25)
_num = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**13, 10**13)).map(str)
_lat = st.one_of(st.floats(-90, 90), st.floats(-200, 200), st.just("nan"), st.just(""), _text).map(str)
_lon = st.one_of(st.floats(-180, 180), st.floats(-400, 400), st.just(""), _text).map(str)
_time = st.one_of(
    st.integers(1_600_000_000, 1_600_000_600).map(str),
    st.integers(1_600_000_000_000, 1_600_000_600_000).map(str),
    st.integers(1_600_000_000, 1_600_000_600).map(lambda s: iso(s)),
    _num, _text, st.just(""),
)
_good_row = st.tuples(st.integers(1_600_000_000, 1_600_000_600).map(lambda s: iso(s)),
                      st.floats(60.0, 60.01).map(str), st.floats(24.9, 24.91).map(str), st.floats(0, 40).map(str))
_any_row = st.one_of(
    _good_row.map(list),
    st.tuples(_time, _lat, _lon, st.one_of(_num, st.just(""))).map(list),
    st.lists(_text, min_size=0, max_size=7),
)


def _load(con, data: bytes, fmt=None, vehicle="v"):
    """Ingest bytes inside a transaction that is rolled back; returns (result, quarantine rows, points)."""
    con.execute("BEGIN TRANSACTION")
    try:
        fr = load_gps_file(con, io.BytesIO(data), "sha", None, vehicle=vehicle, fmt=fmt)
        q = con.execute("SELECT row_number, reason FROM quarantine").fetchall()
        p = con.execute("SELECT row_number, lat, lon FROM gps_points").fetchall()
        return fr, q, p
    finally:
        con.execute("ROLLBACK")


@FUZZ
@given(rows=st.lists(_any_row, max_size=40))
def test_csv_rows(con, rows):
    _count("gps csv rows")
    lines = ["time,lat,lon,speed"] + [",".join(r) for r in rows]
    data = ("\n".join(lines) + "\n").encode()
    # blank lines, and rows of exactly four empty fields, are not data
    n_read = sum(1 for r in rows if ",".join(r) != "" and not (len(r) == 4 and not any(r)))
    fr, q, p = _load(con, data, fmt="csv")
    assert fr.rows_ok + fr.rows_bad == n_read
    assert len(q) == fr.rows_bad and len(p) == fr.rows_ok
    assert all(reason for _, reason in q)
    assert {r for r, _ in q}.isdisjoint({r for r, _, _ in p})
    assert all(abs(lat) <= 90 and abs(lon) <= 180 for _, lat, lon in p)


@FUZZ
@given(rows=st.lists(st.tuples(st.sampled_from(["1", "2", "x", ""]), st.sampled_from(["10", "11", ""]),
                               st.one_of(st.floats(0, 20).map(str), _text), st.one_of(st.integers(0, 10**6).map(str), _text),
                               _lat, _lon, st.one_of(st.floats(0, 130).map(str), st.just(""), _text)), max_size=30))
def test_ved_rows(con, rows):
    _count("gps ved rows")
    width = VED_HEADER.count(",") + 1
    lines = [VED_HEADER] + [",".join([d, v, tr, ts, la, lo, sp] + [""] * (width - 7)) for v, tr, d, ts, la, lo, sp in rows]
    fr, q, p = _load(con, ("\n".join(lines) + "\n").encode(), fmt="ved", vehicle=None)
    assert fr.rows_ok + fr.rows_bad == len(rows)
    assert len(q) == fr.rows_bad and all(reason for _, reason in q)


@FUZZ
@given(data=st.one_of(st.binary(max_size=300),
                      st.text(max_size=300).map(str.encode),
                      st.lists(_any_row, max_size=10).map(lambda rs: ("lat;lon;time\n" + "\n".join(";".join(r) for r in rs)).encode())),
       fmt=st.sampled_from([None, "csv", "gpx", "parquet", "fcd", "ved"]))
def test_any_bytes_any_reader(con, data, fmt):
    _count("gps any bytes")
    try:
        fr, q, p = _load(con, data, fmt=fmt)
    except KerbError:
        return
    assert len(q) == fr.rows_bad and len(p) == fr.rows_ok


_pt = st.tuples(st.one_of(st.floats(-95, 95), _text).map(str), st.one_of(st.floats(-185, 185), _text).map(str),
                st.one_of(st.integers(1_600_000_000, 1_600_000_900).map(iso), _text, st.just(None)))


@FUZZ
@given(pts=st.lists(_pt, max_size=15), as_route=st.booleans())
def test_gpx_points(con, pts, as_route):
    _count("gps gpx")
    body = "".join(f'<{"rtept" if as_route else "trkpt"} lat="{la}" lon="{lo}">' + (f"<time>{t}</time>" if t else "")
                   + f'</{"rtept" if as_route else "trkpt"}>' for la, lo, t in pts)
    wrap = f"<rte>{body}</rte>" if as_route else f"<trk><trkseg>{body}</trkseg></trk>"
    data = f'<?xml version="1.0"?><gpx version="1.1" creator="t" xmlns="http://www.topografix.com/GPX/1/1">{wrap}</gpx>'
    try:
        fr, q, p = _load(con, data.encode(), fmt="gpx")
    except KerbError:
        return  # gpxpy refuses a file with an unreadable coordinate: a whole-file error
    assert fr.rows_ok + fr.rows_bad == len(pts) and len(q) == fr.rows_bad


@FUZZ
@given(vehs=st.lists(st.tuples(st.sampled_from(["a", "b", ""]), _lat, _lon, st.one_of(st.floats(0, 50).map(str), _text)),
                     max_size=20))
def test_fcd_vehicles(con, vehs):
    _count("gps fcd")
    steps = "".join(f'<timestep time="{i}.00"><vehicle id="{v}" x="{lo}" y="{la}" speed="{s}"/></timestep>'
                    for i, (v, la, lo, s) in enumerate(vehs))
    data = f'<!-- <fcd-output.geo value="true"/> --><fcd-export>{steps}</fcd-export>'
    fr, q, p = _load(con, data.encode(), fmt="fcd")
    assert fr.rows_ok + fr.rows_bad == len(vehs) and len(q) == fr.rows_bad


@pytest.fixture(scope="module")
def bus(tmp_path_factory):
    import cantools

    d = tmp_path_factory.mktemp("bus")
    (d / "t.dbc").write_text(TEST_DBC)
    (d / "m.toml").write_text(TEST_MAP)
    db = cantools.database.load_file(str(d / "t.dbc"))
    from pipeline.ingest.signals import load_signal_map

    return db, load_signal_map(d / "m.toml", db)


_hex = st.text(alphabet="0123456789ABCDEF", max_size=18)
_frame = st.tuples(st.floats(1.6e9, 1.6e9 + 100), st.sampled_from(["100", "200", "7FF", "1FFFFFFF", "ZZ", ""]), _hex)
_line = st.one_of(_frame.map(lambda f: f"({f[0]:.6f}) can0 {f[1]}#{f[2]}"), _text, st.just("(1.0) can0 100#R"))


@FUZZ
@given(lines=st.lists(_line, max_size=40))
def test_candump_lines(bus, lines):
    _count("can candump lines")
    from pipeline.ingest.can.read import decode_frames, failure_rows, iter_frames

    db, smap = bus
    bad = []
    src = io.BytesIO(("\n".join(lines) + "\n").encode())
    src.name = "fuzz.log"
    try:
        dec = decode_frames(iter_frames(src, ".log", bad), db, smap)
    except KerbError:
        return
    n = sum(1 for line in lines if line.strip())
    assert dec.frames_read + len([b for b in bad if b[2] is not None]) == n
    assert dec.frames_decoded + dec.frames_unknown + dec.frames_failed == dec.frames_read
    assert sum(r[1].startswith(f"{c}") for r, c in zip(failure_rows(dec, db), [f[0] for f in dec.failures.values()])) \
        == len(dec.failures)


_expr = st.recursive(
    st.one_of(st.sampled_from(["A", "B", "C", "AA", "Z", "{A:7}", "{B:0}"]), st.integers(-1000, 1000).map(str),
              st.floats(-1e3, 1e3, allow_nan=False).map(str)),
    lambda inner: st.one_of(
        st.tuples(inner, st.sampled_from(["+", "-", "*", "/", "//", "%", "**"]), inner).map(lambda t: f"({t[0]} {t[1]} {t[2]})"),
        inner.map(lambda e: f"-{e}")),
    max_leaves=8,
)


@FUZZ
@given(text=st.one_of(_expr, st.text(max_size=60)), data=st.binary(max_size=30))
def test_pid_expressions(text, data):
    _count("obd pid equations")
    try:
        eq = compile_equation(text)
    except EquationError:
        return
    assert isinstance(eq, Equation)
    try:
        v = eq(data)
    except EquationError:
        return
    assert isinstance(v, float)


@FUZZ
@given(rows=st.lists(st.tuples(st.one_of(st.integers(1_600_000_000, 1_600_000_100).map(str), _text),
                               st.sampled_from(["7E0", "7E2", "", "xyz"]),
                               st.sampled_from(["010C", "010D", "015B", "0199", "01", "G1", ""]),
                               st.one_of(_hex, _text)), max_size=30))
def test_obd_rows(con, rows):
    _count("obd log rows")
    from pipeline.ingest.obd.read import quantity_map, standard_table
    from pipeline.ingest.obd.stage import load_obd_file

    table = standard_table()
    lines = ["time,header,pid,data"] + [",".join(r) for r in rows]
    con.execute("BEGIN TRANSACTION")
    try:
        fr = load_obd_file(con, io.BytesIO(("\n".join(lines) + "\n").encode()), "sha", None, "v", table,
                           quantity_map(table, standard=True))
        q = con.execute("SELECT count(*) FROM quarantine WHERE reason <> ''").fetchone()[0]
    finally:
        con.execute("ROLLBACK")
    n = sum(1 for r in rows if ",".join(r).strip())
    assert fr.rows_ok + fr.rows_bad + fr.extra["rows_unknown_pid"] == n and q == fr.rows_bad


def _reference_walk(t, lat, lon, max_speed=70.0, reanchor=3):
    """Fix-by-fix statement of the sequence rules (slow, obviously right) to check the fast walk against."""
    import math

    def dist(a, b, c, d):
        p1, p2 = math.radians(a), math.radians(c)
        h = math.sin((p2 - p1) / 2) ** 2 + math.cos(p1) * math.cos(p2) * math.sin(math.radians(d - b) / 2) ** 2
        return 2 * 6371008.8 * math.asin(math.sqrt(min(1.0, h)))

    kept, anchor, cand, cand_n = [], None, None, 0
    for i in range(len(t)):
        if anchor is None:
            anchor = i
            kept.append(i)
            continue
        dt = (t[i] - t[anchor]) / 1e6
        if dt <= 0:
            continue
        if dist(lat[anchor], lon[anchor], lat[i], lon[i]) / dt > max_speed:
            ok = cand_n > 0 and (t[i] - t[cand]) > 0 and \
                dist(lat[cand], lon[cand], lat[i], lon[i]) / ((t[i] - t[cand]) / 1e6) <= max_speed
            cand_n = cand_n + 1 if ok else 1
            cand = i
            if cand_n >= reanchor:
                anchor, cand_n = i, 0
                kept.append(i)
            continue
        anchor, cand_n = i, 0
        kept.append(i)
    return kept


@FUZZ
@given(steps=st.lists(st.tuples(st.sampled_from([0, 1, 1, 1, 1, 2, -1]), st.sampled_from([0.0, 0.0, 0.0, 1e-4, 0.01, -0.01])),
                      min_size=1, max_size=60),
       chunk=st.integers(1, 25))
def test_fast_walk_matches_reference(steps, chunk):
    """The vectorised walk keeps exactly the fixes the fix-by-fix rules keep, across chunk boundaries."""
    import numpy as np

    from pipeline.ingest.gps.fixes import FixValidator

    _count("gps sequence rules vs reference")
    t = np.cumsum([s[0] for s in steps]).astype(np.int64) * 1_000_000 + 1_600_000_000_000_000
    lat = 60.0 + np.cumsum([s[1] for s in steps])
    lon = np.full(len(steps), 24.9)
    v = FixValidator()
    keep = []
    for a in range(0, len(steps), chunk):
        sl = slice(a, a + chunk)
        reasons = np.full(len(t[sl]), None, dtype=object)
        v.check(np.full(len(t[sl]), "k", dtype=object), t[sl], lat[sl], lon[sl], np.arange(len(t))[sl] + 2, reasons)
        keep += [a + i for i in np.flatnonzero(reasons == None)]  # noqa: E711
    assert keep == _reference_walk(t, lat, lon)


@settings(max_examples=min(N, 25), deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)
@given(files=st.lists(st.lists(st.tuples(st.integers(0, 4000), st.integers(1, 40)), min_size=1, max_size=4),
                      min_size=1, max_size=4))
def test_windowed_resplit_equals_full(tmp_path_factory, files):
    """Re-splitting only near each new file gives the same trips as re-splitting everything."""
    from pipeline.ingest.gps.stage import ingest_gps
    from pipeline.ingest.trips import resplit_trips
    from tests.ingest_fixtures import drive, write_csv

    _count("trips windowed vs full re-split")
    d = tmp_path_factory.mktemp("win")
    c = connect(":memory:")
    try:
        for k, bursts in enumerate(files):  # each file: a few bursts of 1 Hz fixes at random offsets (s)
            parts = [drive(n, t0=1_700_000_000 + 60 * start + 0.5 * k) for start, n in bursts]
            t = np.concatenate([p[0] for p in parts])
            order = np.argsort(t, kind="stable")
            keep = order[np.r_[True, np.diff(t[order]) > 0]]
            f = write_csv(d / f"f{k}.csv", t[keep], np.concatenate([p[1] for p in parts])[keep],
                          np.concatenate([p[2] for p in parts])[keep], time_style="s")
            ingest_gps(c, [f], vehicle="v", max_speed_mps=1e9)
        q_trips = "SELECT trip_id, t_start, t_end, n_points, short FROM trips ORDER BY ALL"
        q_pts = "SELECT t, trip_id FROM gps_points ORDER BY ALL"
        windowed = (c.execute(q_trips).fetchall(), c.execute(q_pts).fetchall())
        resplit_trips(c, ["v"])
        assert (c.execute(q_trips).fetchall(), c.execute(q_pts).fetchall()) == windowed
    finally:
        c.close()
