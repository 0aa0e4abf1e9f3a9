"""The nightly chain in process on the real Helsinki network with synthetic GPS traces.

Traces come from :mod:`pipeline.match.synthetic` (random drives on the built segments plus GPS
noise), written as plain CSV into a vehicle inbox, so the test needs no SUMO simulation.
"""

from __future__ import annotations

import json
import shutil

import duckdb
import pytest

from pipeline.db import connect, snapshot_path
from pipeline.nightly.batch import run_nightly
from pipeline.nightly.lineage import sidecar_path
from tests.nightly_fixtures import batch_config, db_checksums, write_ved_day


@pytest.fixture(scope="module")
def setup(tmp_path_factory, helsinki_network, helsinki_pbf):
    root = tmp_path_factory.mktemp("nightly")
    db = root / "kerb.duckdb"
    shutil.copyfile(helsinki_network, db)
    inbox = root / "inbox" / "car1"
    con = connect(db)
    write_ved_day(con, inbox, [1, 2, 3], day=1)
    con.close()
    cfg = batch_config(root, helsinki_pbf, ["car1"], ["expected"])
    first = run_nightly(cfg, db)
    return {"root": root, "db": db, "cfg": cfg, "inbox": inbox, "first": first}


def test_first_batch_runs_every_stage_and_adopts_the_built_network(setup):
    s = setup["first"]["steps"]
    assert s["network"].startswith("adopted")
    assert s["ingest"]["car1/gps"]["files_ingested"] == 1
    assert isinstance(s["match"], dict) and isinstance(s["mine"], dict) and isinstance(s["plan"], dict)
    assert "car1/expected" in s["export"]
    con = duckdb.connect(str(setup["db"]), read_only=True)
    assert con.execute("SELECT count(*) FROM schedules WHERE vehicle_id = 'car1'").fetchone()[0] > 0
    assert con.execute("SELECT count(*) FROM trips WHERE NOT matched").fetchone()[0] == 0
    con.close()
    assert snapshot_path(setup["db"]).exists()


def test_lineage_links_schedules_and_export_to_input_files(setup):
    con = duckdb.connect(str(setup["db"]), read_only=True)
    run_ids = {r[0] for r in con.execute("SELECT DISTINCT run_id FROM schedules").fetchall()}
    lin = con.execute("SELECT run_id, input_kind, input_sha256 FROM lineage").fetchall()
    files = {r[0] for r in con.execute("SELECT sha256 FROM ingested_files WHERE kind = 'gps'").fetchall()}
    con.close()
    assert {r[0] for r in lin} == run_ids
    assert files <= {r[2] for r in lin if r[1] == "gps"}
    assert any(r[1] == "osm" for r in lin)
    export = setup["root"] / "exports" / "car1.expected.kerb"
    side = json.loads(sidecar_path(export).read_text())
    assert side["schedule_run_ids"] == sorted(run_ids)
    assert files <= {i["sha256"] for i in side["inputs"]}


def test_no_new_files_is_a_no_op(setup):
    before = db_checksums(setup["db"])
    out = run_nightly(setup["cfg"], setup["db"])
    assert all(v in ("unchanged", "no new files", "no unmatched trips") or str(v).startswith("skipped")
               for k, v in out["steps"].items()), out["steps"]
    assert db_checksums(setup["db"]) == before


def test_same_file_under_another_name_is_not_ingested_again(setup):
    src = sorted(setup["inbox"].glob("*.csv"))[0]
    shutil.copyfile(src, setup["inbox"] / ("copy_of_" + src.name))
    before = db_checksums(setup["db"])
    out = run_nightly(setup["cfg"], setup["db"])
    assert out["steps"]["ingest"] == "no new files"
    assert db_checksums(setup["db"]) == before


def test_tampered_export_is_rewritten(setup):
    from pipeline.errors import KerbError
    from pipeline.vehicle import load

    f = setup["root"] / "exports" / "car1.expected.kerb"
    data = bytearray(f.read_bytes())
    data[len(data) // 2] ^= 0xFF
    f.write_bytes(bytes(data))
    with pytest.raises(KerbError):
        load(f)
    out = run_nightly(setup["cfg"], setup["db"])
    assert "car1/expected" in out["steps"]["export"]
    load(f)


def test_a_new_file_re_runs_only_what_depends_on_it(setup):
    con = connect(setup["db"])
    write_ved_day(con, setup["inbox"], [7, 8], day=2)
    con.close()
    out = run_nightly(setup["cfg"], setup["db"])
    assert out["steps"]["ingest"]["car1/gps"]["files_ingested"] == 1
    assert isinstance(out["steps"]["mine"], dict) and "car1" in out["steps"]["mine"]
    assert out["steps"]["network"] == "unchanged"


def test_a_broken_file_is_reported_and_the_rest_goes_on(setup):
    bad = setup["inbox"] / "zz_broken.csv"
    bad.write_text("this is not a gps file\n")
    con = connect(setup["db"])
    good = write_ved_day(con, setup["inbox"], [11], day=3)
    con.close()
    out = run_nightly(setup["cfg"], setup["db"])
    assert any("zz_broken.csv" in e for e in out["errors"]), out.get("errors")
    assert out["steps"]["ingest"]["car1/gps"]["files_ingested"] == 1
    con = duckdb.connect(str(setup["db"]), read_only=True)
    names = {r[0] for r in con.execute("SELECT path FROM ingested_files").fetchall()}
    con.close()
    assert str(good) in names and str(bad) not in names
    bad.unlink()


def test_nightly_exports_the_adaptive_policy(setup):
    """The car's default file (the trip-aware policy) is written beside the schedule tables and
    answers with the prefix since ignition."""
    from pipeline.vehicle import load

    f = setup["root"] / "exports" / "car1.policy.kerb"
    sched = load(f)
    assert sched.header["problem"] == "policy"
    con = duckdb.connect(str(setup["db"]), read_only=True)
    route = con.execute("SELECT segments FROM routes WHERE vehicle_id = 'car1' ORDER BY count DESC LIMIT 1").fetchone()[0]
    con.close()
    xs = [sched.decide(s, 0.22, 12, prefix=list(route[:k + 1])) for k, s in enumerate(route)]
    assert all(0.0 <= x <= 1.0 for x in xs)
    assert sched.decide(route[0], 0.0, 12, prefix=[route[0]]) == 0.0
