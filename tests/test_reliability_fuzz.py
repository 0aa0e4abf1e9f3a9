"""Reliability: fuzzed inputs for every reader and for ``kerb solve`` instances (hypothesis).

Each test feeds generated files (good rows mixed with damaged ones) to a reader in process and
checks the contract: the reader either refuses the whole file with one :class:`KerbError`, or
accounts for every row (``rows_ok + rows_bad == rows written``, and the tables grew by exactly
that much) — never another exception. A crash fails the test it happens in at once (hypothesis
then shrinks it to the smallest input), so each test holds its own outcome, run alone or with
the rest. Case counts per reader are written to ``reliability_fuzz.json`` in the session's
temporary folder (its path is printed in the summary). The default run is 10,756 cases (about
40 s on an idle 2-core machine), so the file is marked ``slow`` (CI runs it: ``KERB_SLOW=1``);
``KERB_FUZZ_SCALE`` multiplies the counts (e.g. 0.2 for a quick look).

``python -m pytest -p tests.inject_crash`` with ``KERB_INJECT_CRASH=module:function`` makes one
reader raise, to see the test that uses it fail on its own (``-k``).
"""

from __future__ import annotations

import json
import math
import os
import string
from collections import Counter
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pipeline.db import connect
from pipeline.errors import KerbError

pytestmark = pytest.mark.slow

SCALE = float(os.environ.get("KERB_FUZZ_SCALE", "1"))

#: reader -> {"cases": n, "crashes": n, "rows_lost": n, "refused": n}
STATS: dict[str, Counter] = {}


def _settings(n: int):
    return settings(max_examples=max(1, int(n * SCALE)), deadline=None, derandomize=True, database=None,
                    suppress_health_check=list(HealthCheck))


def _crash(reader: str, message: str) -> None:
    """A reader raised something other than a KerbError: count it and fail the calling test."""
    _count(reader, crashes=1)
    raise AssertionError(message[:2000])


def _count(reader: str, **kw) -> None:
    c = STATS.setdefault(reader, Counter())
    c["cases"] += 1
    c.update(kw)


@pytest.fixture(scope="module", autouse=True)
def _report(tmp_path_factory):
    yield
    OUT = tmp_path_factory.getbasetemp() / "reliability_fuzz.json"
    old = json.loads(OUT.read_text()) if OUT.exists() else {}
    old.update({k: dict(v) for k, v in STATS.items()})
    old["_total_cases"] = sum(v.get("cases", 0) for k, v in old.items() if not k.startswith("_"))
    OUT.write_text(json.dumps(old, indent=2, sort_keys=True))


@pytest.fixture(scope="module")
def con(tmp_path_factory):
    c = connect(tmp_path_factory.mktemp("fuzz") / "fuzz.duckdb")
    yield c
    c.close()


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    return tmp_path_factory.mktemp("fuzzfiles")


_serial = iter(range(10**9))


def _file(workdir: Path, suffix: str, data: bytes | str) -> Path:
    p = workdir / f"case{next(_serial)}{suffix}"
    p.write_bytes(data.encode("utf-8", "surrogatepass") if isinstance(data, str) else data)
    return p


def _rows(con, table: str) -> int:
    return con.execute(f"SELECT count(*) FROM {table}").fetchone()[0]


# --------------------------------------------------------------------------------------------
# Value strategies: mostly plausible, sometimes broken
# --------------------------------------------------------------------------------------------
_junk = st.text(alphabet=string.ascii_letters + string.digits + " .-+:eE_/\\;|#\t\u00e9\u2603\ufeff", max_size=12)
_num = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(-10**12, 10**12).map(str),
    st.sampled_from(["", "nan", "NaN", "inf", "-inf", "1e308", "-0", "0x10", "1,5", " 12 ", "null", "None"]),
    _junk,
)


def _lat(good: bool):
    return st.floats(60.15, 60.18).map(lambda v: f"{v:.6f}") if good else _num


def _lon(good: bool):
    return st.floats(24.92, 24.96).map(lambda v: f"{v:.6f}") if good else _num


_times_good = st.integers(1_600_000_000, 1_600_086_400)
_time_bad = st.one_of(_num, st.sampled_from(["2020-13-01T00:00:00Z", "2020-02-30 10:00", "yesterday",
                                             "1600000000000000000000", "-1", "T", "2020-01-01T25:61:61"]))


#: Hostile field values (drawn by the seeded generators below, which are far faster than
#: drawing every field through hypothesis; hypothesis still picks seeds, sizes and mixes).
NASTY = ["", "nan", "NaN", "inf", "-inf", "1e308", "-1e308", "-0", "0x10", "1,5", " 12 ", "null", "None", "95.1",
         "-181", "1e-320", "9" * 40, "\u00e9", "\u2603", "\ufeff", "\t", "2020-13-01T00:00:00Z", "2020-02-30 10:00",
         "yesterday", "-1", "T", "2020-01-01T25:61:61", "1600000000000000000000", ";", "|", "\\", "#", "\x00"]


def _rnd_junk(rnd) -> str:
    if rnd.random() < 0.6:
        return rnd.choice(NASTY)
    return "".join(rnd.choice(string.ascii_letters + string.digits + " .-+:eE_/") for _ in range(rnd.randint(0, 10)))


@st.composite
def gps_rows(draw):
    """(header, CSV data lines). Good rows have increasing times so trips exist."""
    rnd = __import__("random").Random(draw(st.integers(0, 2**32 - 1)))
    n = draw(st.integers(0, 40))
    p_bad = draw(st.sampled_from([0.0, 0.1, 0.3, 0.7, 1.0]))
    t = rnd.randint(1_600_000_000, 1_600_086_400)
    rows = []
    for _ in range(n):
        good = rnd.random() >= p_bad
        t += rnd.randint(0, 400) if good else 0
        fields = [str(t), f"{rnd.uniform(60.15, 60.18):.6f}", f"{rnd.uniform(24.92, 24.96):.6f}",
                  f"{rnd.uniform(0, 40):.2f}"]
        if not good:
            for i in rnd.sample(range(4), rnd.randint(1, 4)):
                fields[i] = _rnd_junk(rnd)
            if rnd.random() < 0.3:
                k = rnd.randint(0, 6)
                fields = fields[:k] if k < 4 else fields + [_rnd_junk(rnd) for _ in range(k - 3)]
        rows.append(",".join(f.replace(",", ";").replace('"', "'") for f in fields))
    # A row whose text is only whitespace counts as blank for every CSV reader: not a row.
    rows = [r if r.strip(" ,\t\ufeff\x00") else "x" for r in rows]
    header = draw(st.sampled_from(["time,lat,lon,speed", "timestamp,latitude,longitude,speed_mps",
                                   "t,lat,lng,speed"]))
    return header, rows


# --------------------------------------------------------------------------------------------
# GPS: CSV and GPX through the real ingest stage
# --------------------------------------------------------------------------------------------
def _rows_ok_bad(out: dict) -> int:
    return out["rows_ok"] + out["rows_bad"]


def _one_row_per_bad_row(out: dict) -> range:
    return range(out["rows_bad"], out["rows_bad"] + 1)


def _check_ingest(reader: str, con, fn, path: Path, n_rows: int, accounted=_rows_ok_bad,
                  quarantined=_one_row_per_bad_row):
    """One ingest call on a fuzzed file: refused whole (one KerbError, quarantine untouched) or
    every written row accounted for (``accounted(result) == n_rows``, and the quarantine rows added
    ``in quarantined(result)``); any other exception fails the test."""
    before_q = _rows(con, "quarantine")
    try:
        out = fn(con, [str(path)])
    except KerbError:
        _count(reader, refused=1)
        assert _rows(con, "quarantine") == before_q, "a refused file left quarantine rows"
        return
    except Exception as e:  # noqa: BLE001 - a crash is what this test counts
        _crash(reader, f"{reader} crashed on {path}: {type(e).__name__}: {e}")
    if out.get("files_skipped_as_already_ingested"):
        _count(reader, skipped_duplicate=1)
        return
    lost = n_rows - accounted(out)
    _count(reader, rows_lost=abs(lost), rows=n_rows)
    assert lost == 0, f"{reader}: {n_rows} rows written, {accounted(out)} accounted for: {out}"
    added = _rows(con, "quarantine") - before_q
    assert added in quarantined(out), f"{reader}: {added} quarantine rows for {out}"


def _read_rows(reader: str, path: Path, fmt: str, n_rows: int) -> str:
    """Reader + validator, no database: every written row comes out as a fix or a bad row.

    Returns ``"refused"`` (one KerbError for the whole file) or ``"read"``; a crash fails the test."""
    from pipeline.ingest.gps.read import read_gps
    from pipeline.ingest.gps.stage import validate_chunk
    from pipeline.ingest.gps.fixes import FixValidator

    try:
        v = FixValidator()
        seen = bad = 0
        for chunk in read_gps(path, fmt):
            validate_chunk(chunk, v, "fz", str(path))
            seen += len(chunk)
            bad += len(chunk.bad)
    except KerbError:
        _count(reader, refused=1)
        return "refused"
    except Exception as e:  # noqa: BLE001
        _crash(reader, f"{reader} crashed on {path}: {type(e).__name__}: {e}")
    lost = n_rows - (seen + bad)
    _count(reader, rows=n_rows, rows_lost=abs(lost))
    assert lost == 0, f"{reader}: {n_rows} rows written, {seen} read + {bad} unsplittable"
    return "read"


@_settings(1500)
@given(case=gps_rows())
def test_fuzz_gps_csv_reader(workdir, case):
    header, rows = case
    path = _file(workdir, ".csv", "\n".join([header, *rows]) + "\n")
    _read_rows("gps_csv_reader", path, "csv", len(rows))


@_settings(60)
@given(case=gps_rows())
def test_fuzz_gps_csv_ingest(con, workdir, case):
    from pipeline.ingest.gps.stage import ingest_gps

    header, rows = case
    path = _file(workdir, ".csv", "\n".join([header, *rows]) + "\n")
    _check_ingest("gps_csv_ingest", con, lambda c, p: ingest_gps(c, p, vehicle="fz", fmt="csv"), path, len(rows))


@st.composite
def gpx_doc(draw):
    n = draw(st.integers(0, 25))
    t = draw(_times_good)
    pts = []
    for _ in range(n):
        good = draw(st.booleans()) or draw(st.booleans())
        t += draw(st.integers(1, 60))
        from datetime import datetime, timezone

        ts = datetime.fromtimestamp(t - (0 if good else draw(st.integers(0, 900))), timezone.utc).strftime(
            "%Y-%m-%dT%H:%M:%SZ")
        lat, lon = draw(_lat(True)), draw(_lon(True))
        if not good:  # values gpxpy parses but the validator must reject: range, jumps, repeats
            lat = draw(st.sampled_from([lat, "95.1", "-91", "0", "60.9"]))
            lon = draw(st.sampled_from([lon, "200.5", "-181", "0", "25.9"]))
        esc = lambda s: s.replace("&", "&amp;").replace("<", "&lt;").replace('"', "&quot;")  # noqa: E731
        if not good and draw(st.integers(0, 15)) == 0:  # structurally broken point: whole file refused
            pts.append(f'<trkpt lat="{esc(draw(_num))}"><time>{esc(draw(_time_bad))}</time></trkpt>')
        else:
            pts.append(f'<trkpt lat="{esc(lat)}" lon="{esc(lon)}"><time>{esc(ts)}</time></trkpt>')
    doc = ('<?xml version="1.0"?><gpx version="1.1" creator="fuzz" xmlns="http://www.topografix.com/GPX/1/1">'
           f"<trk><trkseg>{''.join(pts)}</trkseg></trk></gpx>")
    if draw(st.integers(0, 9)) == 0:  # truncated file: must be refused as a whole, not crash
        doc = doc[: draw(st.integers(0, len(doc) - 1))]
        return doc, None
    return doc, n


@_settings(600)
@given(case=gpx_doc())
def test_fuzz_gps_gpx_reader(workdir, case):
    doc, n = case
    path = _file(workdir, ".gpx", doc)
    if n is None:  # truncated: refused as a whole (or, if the cut left a well-formed prefix, read)
        from pipeline.ingest.gps.read import read_gps

        try:
            for _ in read_gps(path, "gpx"):
                pass
            _count("gps_gpx_truncated")
        except KerbError:
            _count("gps_gpx_truncated", refused=1)
        except Exception as e:  # noqa: BLE001
            _crash("gps_gpx_truncated", f"gpx reader crashed on truncated {path}: {type(e).__name__}: {e}")
        return
    _read_rows("gps_gpx_reader", path, "gpx", n)


@_settings(25)
@given(case=gpx_doc())
def test_fuzz_gps_gpx_ingest(con, workdir, case):
    from pipeline.ingest.gps.stage import ingest_gps

    doc, n = case
    if n is None:
        return
    path = _file(workdir, ".gpx", doc)
    _check_ingest("gps_gpx_ingest", con, lambda c, p: ingest_gps(c, p, vehicle="fz", fmt="gpx"), path, n)


@_settings(2500)
@given(data=st.binary(max_size=300))
def test_fuzz_gps_random_bytes(workdir, data):
    """Arbitrary bytes, format auto-detected: refused, or read without a crash."""
    from pipeline.ingest.gps.read import read_gps
    from pipeline.ingest.gps.stage import validate_chunk
    from pipeline.ingest.gps.fixes import FixValidator

    path = _file(workdir, ".dat", data)
    try:
        v = FixValidator()
        n = 0
        for chunk in read_gps(path):
            validate_chunk(chunk, v, "fz", str(path))
            n += len(chunk) + len(chunk.bad)
        _count("gps_bytes", rows=n)
    except KerbError:
        _count("gps_bytes", refused=1)
    except Exception as e:  # noqa: BLE001
        _crash("gps_bytes", f"gps reader crashed on {data!r}: {type(e).__name__}: {e}")


# --------------------------------------------------------------------------------------------
# kerb solve instances
# --------------------------------------------------------------------------------------------
_seg_ids = st.sampled_from([f"s{i}" for i in range(8)])
_bad_value = st.one_of(st.none(), st.booleans(), st.text(max_size=4), st.just(float("nan")), st.just(-1.0),
                       st.just(float("inf")), st.lists(st.integers(), max_size=2), st.dictionaries(st.text(max_size=2), st.integers(), max_size=2))


_CLEAN = {"on": True}


def _maybe(draw, good, p_bad: int = 12):
    """Mostly ``good``; one time in ``p_bad`` a broken value (never in a clean instance)."""
    if _CLEAN["on"]:
        return good
    return draw(_bad_value) if draw(st.integers(0, p_bad - 1)) == 0 else good


@st.composite
def solve_instances(draw):
    _CLEAN["on"] = draw(st.booleans())
    segs = draw(st.lists(_seg_ids, min_size=1, max_size=8, unique=True))
    segments = {s: {"energy_kwh": _maybe(draw, draw(st.floats(0, 0.5))),
                    "pedestrians": _maybe(draw, draw(st.floats(0, 500) | st.integers(0, 3).map(float))),
                    "flow": _maybe(draw, draw(st.floats(0, 3)))} for s in segs}
    routes_of = st.lists(st.lists(st.sampled_from(segs), min_size=1, max_size=6),
                         min_size=1, max_size=5)

    def routes():
        return [{"id": f"R{i}", "segments": r, "count": _maybe(draw, draw(st.integers(0, 50)))}
                for i, r in enumerate(draw(routes_of))]

    problem = _maybe(draw, draw(st.sampled_from(["expected", "robust", "flow"])), 30)
    data = {"problem": problem, "segments": segments}
    if draw(st.integers(0, 4)) == 0:
        data["fleet"] = [{"id": f"g{k}", "vehicles": _maybe(draw, draw(st.integers(1, 30))),
                          "budget_kwh": _maybe(draw, draw(st.floats(0, 1.5))), "origin": draw(st.sampled_from(segs)),
                          "routes": routes()} for k in range(draw(st.integers(1, 3)))]
        if draw(st.booleans()):
            data["pollutant_caps"] = {s: draw(st.floats(0, 2000)) for s in draw(st.lists(st.sampled_from(segs), max_size=2))}
    else:
        data.update(budget_kwh=_maybe(draw, draw(st.floats(0, 1.5))), origin=_maybe(draw, draw(st.sampled_from(segs)), 20),
                    routes=routes())
    if draw(st.integers(0, 3)) == 0:
        data["green_zones"] = draw(st.lists(st.sampled_from(segs + ["zz"]), max_size=3))
    if not _CLEAN["on"] and draw(st.integers(0, 20)) == 0:
        data[draw(st.sampled_from(["extra", "origin", "routes", "segments"]))] = draw(_bad_value)
    return data


def _check_solution(inst, sol) -> None:
    assert sol.status in ("optimal", "infeasible")
    if sol.status != "optimal":
        assert sol.message
        return
    xs = sol.x.values() if not inst.fleet else [v for g in sol.x.values() for v in g.values()]
    assert all(-1e-9 <= v <= 1 + 1e-9 for v in xs), sol.x
    if inst.fleet:
        return
    tol = 1e-6 * max(1.0, inst.budget_kwh)
    if inst.problem == "robust":
        assert sol.worst_route_energy_kwh <= inst.budget_kwh + tol
    else:
        assert sol.expected_energy_kwh <= inst.budget_kwh + tol
    for g in inst.green_zones:
        if g in sol.x:
            assert sol.x[g] >= 1 - 1e-9


@_settings(1500)
@given(data=solve_instances())
def test_fuzz_solve_instances(data):
    from pipeline.plan.instance import parse_instance
    from pipeline.plan.solve import solve_instance

    try:
        inst = parse_instance(json.loads(json.dumps(data, allow_nan=True)), "fuzz.json")
    except KerbError:
        _count("solve", refused=1)
        return
    try:
        sol = solve_instance(inst)
    except KerbError:
        _count("solve", refused=1)
        return
    except Exception as e:  # noqa: BLE001
        _crash("solve", f"solve crashed on {json.dumps(data)[:400]}: {type(e).__name__}: {e}")
    _check_solution(inst, sol)
    _count("solve", solved=1, optimal=int(sol.status == "optimal"))


@_settings(1500)
@given(text=st.one_of(st.text(max_size=200), st.binary(max_size=200).map(lambda b: b.decode("latin-1"))))
def test_fuzz_solve_json_text(workdir, text):
    from pipeline.plan.instance import load_instance

    path = _file(workdir, ".json", text)
    try:
        load_instance(path)
        _count("solve_text")
    except KerbError:
        _count("solve_text", refused=1)
    except Exception as e:  # noqa: BLE001
        _crash("solve_text", f"load_instance crashed on {text!r}: {type(e).__name__}: {e}")


# --------------------------------------------------------------------------------------------
# kerb.toml (the nightly's own reader)
# --------------------------------------------------------------------------------------------
_toml_lines = st.sampled_from([
    "[network]", 'osm = "city.osm"', "osm = 5", 'osm = "nope.osm"', "max_segment_m = 50", "max_segment_m = -1",
    "max_segment_m = nan", "build_sumo = false", "[[vehicles]]", 'id = "car1"', 'id = ""', "id = 3",
    'inbox = "inbox"', 'inbox = ["inbox", "gone"]', 'gps = ["*.csv"]', "gps = []", 'can = ["*.log"]',
    'dbc = "car.dbc"', "[plan]", 'problems = ["expected"]', 'problems = ["nope"]', "budget_kwh = 1.5",
    'budget_kwh = "x"', 'energy_statistic = "max"', "[validate]", "trips = 2", "trips = -1", "[export]",
    'folder = "out"', "[[density]]", 'path = "*.xml"', "[bogus]", "x = 1", "= broken", '"', "[vehicles]",
    "vehicles = 3", "density = 1", "plan = []",
])


_TOML_GOOD = ['[network]', 'osm = "city.osm"', '[[vehicles]]', 'id = "car1"', 'inbox = "inbox"', 'gps = ["*.csv"]',
              '[plan]', 'budget_kwh = 1.5', '[validate]', 'trips = 2', '[export]', 'folder = "out"']


@st.composite
def toml_docs(draw):
    if draw(st.integers(0, 3)) == 0:
        return draw(st.lists(_toml_lines, max_size=14))
    lines = list(_TOML_GOOD)
    for _ in range(draw(st.integers(0, 3))):
        op = draw(st.integers(0, 2))
        i = draw(st.integers(0, len(lines)))
        if op == 0 and lines:
            lines.pop(min(i, len(lines) - 1))
        elif op == 1:
            lines.insert(i, draw(_toml_lines))
        elif lines:
            lines[min(i, len(lines) - 1)] = draw(_toml_lines)
    return lines


@_settings(2000)
@given(lines=toml_docs())
def test_fuzz_nightly_config(workdir, lines):
    from pipeline.nightly.config import load_config

    base = workdir / "cfg"
    (base / "inbox").mkdir(parents=True, exist_ok=True)
    (base / "city.osm").write_text("<osm/>")
    (base / "car.dbc").write_text("VERSION \"\"")
    path = base / f"k{next(_serial)}.toml"
    path.write_text("\n".join(lines) + "\n")
    try:
        cfg = load_config(path)
        _count("kerb_toml", loaded=1)
        assert cfg.vehicles and cfg.osm.is_file()
    except KerbError as e:
        _count("kerb_toml", refused=1)
        assert str(e).startswith(str(path)), str(e)
    except Exception as e:  # noqa: BLE001
        _crash("kerb_toml", f"load_config crashed on {lines}: {type(e).__name__}: {e}")


# --------------------------------------------------------------------------------------------
# CAN: candump logs through python-can + cantools (a DBC made here with cantools)
# --------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def can_db(tmp_path_factory):
    dbc = """VERSION ""
NS_ :
BS_:
BU_: ECU
BO_ 180 SPEED: 8 ECU
 SG_ SPEED : 0|16@1+ (0.01,0) [0|655.35] "km/h" ECU
BO_ 944 BATTERY: 8 ECU
 SG_ CURRENT : 0|16@1- (0.1,0) [-3276.8|3276.7] "A" ECU
 SG_ VOLTAGE : 16|16@1+ (0.1,0) [0|6553.5] "V" ECU
 SG_ SOC : 32|8@1+ (0.5,0) [0|127.5] "%" ECU
BO_ 452 ENGINE_RPM: 4 ECU
 SG_ RPM : 0|16@1+ (1,0) [0|65535] "rpm" ECU
 SG_ ENGINE_RUNNING : 16|1@1+ (1,0) [0|1] "" ECU
"""
    path = tmp_path_factory.mktemp("dbc") / "fuzz.dbc"
    path.write_text(dbc)
    from pipeline.ingest.can.read import load_dbc
    from pipeline.ingest.signals import load_signal_map

    d = load_dbc(path)
    return path, d, load_signal_map(None, d)


@st.composite
def candump_lines(draw):
    rnd = __import__("random").Random(draw(st.integers(0, 2**32 - 1)))
    t = rnd.uniform(1.6e9, 1.7e9)
    out = []
    for _ in range(draw(st.integers(0, 80))):
        t += rnd.uniform(0, 0.5)
        kind = rnd.randint(0, 9)
        fid = rnd.choice(["0B4", "3B0", "1C4", "7FF", "123", "18FEF100"])
        data = bytes(rnd.randrange(256) for _ in range(rnd.randint(0, 8))).hex().upper()
        if kind <= 5:
            out.append(f"({t:.6f}) can0 {fid}#{data}")
        elif kind == 6:
            out.append(f"({t:.6f}) can1 {fid}#R")
        elif kind == 7:
            out.append(f"({_rnd_junk(rnd)}) can0 {fid}#{data}")
        elif kind == 8:
            out.append(f"({t:.6f}) can0 {_rnd_junk(rnd)}#{_rnd_junk(rnd)}")
        else:
            out.append(_rnd_junk(rnd))
    return [ln for ln in out if ln.strip()]


@_settings(1000)
@given(lines=candump_lines())
def test_fuzz_can_candump_reader(workdir, can_db, lines):
    from pipeline.ingest.can.read import decode_frames, iter_frames

    _, db, smap = can_db
    path = _file(workdir, ".log", "\n".join(lines) + "\n")
    bad: list = []
    try:
        dec = decode_frames(iter_frames(path, None, bad), db, smap)
    except KerbError:
        _count("can_candump", refused=1)
        return
    except Exception as e:  # noqa: BLE001
        _crash("can_candump", f"CAN reader crashed on {lines[:5]}: {type(e).__name__}: {e}")
    parts = dec.frames_decoded + dec.frames_unknown + dec.frames_failed + dec.frames_other_channel
    lost = len(lines) - (dec.frames_read + len(bad))
    _count("can_candump", rows=len(lines), rows_lost=abs(lost) + abs(dec.frames_read - parts))
    assert lost == 0, f"{len(lines)} lines, {dec.frames_read} frames + {len(bad)} bad"
    assert parts == dec.frames_read


@_settings(25)
@given(lines=candump_lines())
def test_fuzz_can_ingest(con, workdir, can_db, lines):
    from pipeline.ingest.can.stage import ingest_can

    path = _file(workdir, ".log", "\n".join(lines) + "\n")
    # A line is a frame read (decoded, unknown or failed) or a bad line; failed frames count in
    # rows_bad too, so they are taken out of it once. A bad line is one quarantine row, failed
    # frames one row per (frame id, error): at least one for any failures, at most one each.
    _check_ingest("can_ingest", con, lambda c, p: ingest_can(c, p, vehicle="fz", dbc=can_db[0]), path, len(lines),
                  accounted=lambda out: out["frames_read"] + out["rows_bad"] - out["frames_failed"],
                  quarantined=lambda out: range(out["rows_bad"] - out["frames_failed"] + (out["frames_failed"] > 0),
                                                out["rows_bad"] + 1))


# --------------------------------------------------------------------------------------------
# Pedestrian density: segment_id,hour,persons CSV
# --------------------------------------------------------------------------------------------
@st.composite
def density_rows(draw):
    rnd = __import__("random").Random(draw(st.integers(0, 2**32 - 1)))
    rows = []
    for _ in range(draw(st.integers(0, 40))):
        sid = rnd.choice(["s1", "s2", "nope", "", _rnd_junk(rnd)])
        hour = str(rnd.randint(-2, 26)) if rnd.random() < 0.8 else _rnd_junk(rnd)
        persons = repr(rnd.uniform(0, 500)) if rnd.random() < 0.8 else _rnd_junk(rnd)
        rows.append(",".join(x.replace(",", ";").replace('"', "'") for x in [sid, hour, persons]))
    return [r for r in rows if r.strip(" ,\t\ufeff\x00")]


@_settings(80)
@given(rows=density_rows())
def test_fuzz_density_csv(con, workdir, rows):
    from pipeline.ingest.density.stage import ingest_density

    if not _rows(con, "segments"):
        con.execute("INSERT INTO segments (segment_id, length_m) VALUES ('s1', 10), ('s2', 20)")
    path = _file(workdir, ".csv", "\n".join(["segment_id,hour,persons", *rows]) + "\n")
    _check_ingest("density_csv", con, lambda c, p: ingest_density(c, p[0]), path, len(rows))


def test_empty_gpx_is_not_a_crash(con, workdir):
    """Regression: found by the GPX fuzz (IndexError in check_values on an empty chunk), fixed in ingest."""
    from pipeline.ingest.gps.stage import ingest_gps

    path = _file(workdir, ".gpx", '<?xml version="1.0"?><gpx version="1.1" creator="t" '
                                  'xmlns="http://www.topografix.com/GPX/1/1"><trk><trkseg></trkseg></trk></gpx>')
    try:
        out = ingest_gps(con, [str(path)], vehicle="fz", fmt="gpx")
    except KerbError:
        return
    assert out["rows_ok"] + out["rows_bad"] == 0


def test_cr_nul_gps_file_is_refused_cleanly(workdir):
    """Regression: found by the random-bytes fuzz (_csv.Error escaped for b'\\r\\x00'), fixed in ingest."""
    assert _read_rows("gps_cr_nul", _file(workdir, ".dat", b"\r\x00"), None, 0) == "refused"
