"""``kerb export --out`` never replaces what it must not: the database, a FIFO, a symlink's
target, a folder, a file kerb did not write; bad names end in one error line."""

from __future__ import annotations

import json
import os

import pytest



@pytest.fixture(scope="module")
def planned(tmp_path_factory, fill_tables):
    from pipeline.db import connect
    from pipeline.keys import init_keys
    from pipeline.plan.stage import plan

    d = tmp_path_factory.mktemp("exportsafe")
    db = d / "kerb.duckdb"
    con = connect(db)
    fill_tables(con)
    plan(con, "v1", "expected")
    con.close()
    return db, init_keys(d / "keys")


def test_out_refused_nothing_replaced(planned, tmp_path, in_process):
    db, _ = planned
    db_bytes = db.read_bytes()
    fifo = tmp_path / "fifo.kerb"
    os.mkfifo(fifo)
    victim = tmp_path / "victim.txt"
    victim.write_text("not kerb's\n")
    link = tmp_path / "link.kerb"
    link.symlink_to(victim)
    cases = {
        str(db): "is the database",
        str(fifo): "FIFO",
        str(link): "symlink",
        str(victim): "not a file kerb wrote",
        str(tmp_path): "folder",
        "": "empty",
        str(tmp_path / ("n" * 300)): "file name is 300 characters",
        "/proc/self/kerb.out": "system folder",
    }
    for out, word in cases.items():
        code, _, err = in_process("--db", str(db), "export", "--vehicle", "v1", "--out", out)
        assert code == 2, out
        assert word in err and err.count("\n") == 1, (out, err)
    assert db.read_bytes() == db_bytes
    assert fifo.is_fifo() and link.is_symlink() and victim.read_text() == "not kerb's\n"
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_versions_grow_and_signed_export_verifies(planned, tmp_path, in_process):
    db, keys = planned
    out = tmp_path / "v1.kerb"
    seen = []
    for _ in range(2):
        code, stdout, err = in_process("--db", str(db), "--json", "export", "--vehicle", "v1", "--out",
                                        str(out), "--key", keys["private_key"])
        assert code == 0, err
        seen.append(json.loads(stdout)["version"])
    assert seen[1] == seen[0] + 1
    from pipeline.keys import load_public_key
    from pipeline.vehicle import VehicleSchedule

    s = VehicleSchedule.load(out, load_public_key(keys["public_key"]))
    assert s.header["version"] == seen[1] and s.header["key_id"] == keys["key_id"]
    # a planted symlink at a predictable temp name is never followed: mkstemp picks its own name
    victim = tmp_path / "victim"
    victim.write_text("keep")
    for pid in range(os.getpid() - 5, os.getpid() + 50):
        (tmp_path / f".v1.kerb.{pid}.tmp").symlink_to(victim)
    assert in_process("--db", str(db), "export", "--vehicle", "v1", "--out", str(out),
                       "--key", keys["private_key"])[0] == 0
    assert victim.read_text() == "keep"

def test_vehicle_ids_checked_at_the_door(planned, tmp_path, in_process):
    db, _ = planned
    for vid, word in [("a\nb", "control character"), ("x" * 200, "characters long"), ("", "non-empty")]:
        code, _, err = in_process("--db", str(db), "export", "--out", str(tmp_path / "x.kerb"), "--vehicle", vid)
        assert code == 2 and word in err, err
