"""Vehicle export file: round trip against the schedules table, refusal of truncated or edited
files (through the CLI), and a lookup that needs only the standard library."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from tests.support import REPO


@pytest.fixture(scope="module")
def exported(tmp_path_factory, fill_tables):
    from pipeline.db import connect
    from pipeline.export.stage import export_vehicle
    from pipeline.keys import init_keys
    from pipeline.plan.stage import plan

    d = tmp_path_factory.mktemp("export")
    keys = init_keys(d / "keys")
    db = d / "kerb.duckdb"
    con = connect(db)
    fill_tables(con)
    con.execute("INSERT INTO network_meta VALUES ('fingerprint', 'osm:test-1')")
    plan(con, "v1", "expected")
    plan(con, "v1", "robust")
    files = {p: export_vehicle(con, "v1", d / f"v1.{p}.kerb", p, key=keys["private_key"])
             for p in ("expected", "robust")}
    con.close()
    for info in files.values():
        info["pub"] = keys["public_key"]
    return db, files


def test_roundtrip_matches_table(exported):
    from pipeline.db import connect
    from pipeline.plan.problems import interpolate
    from pipeline.plan.schedule import x_closed_form
    from pipeline.vehicle import VehicleSchedule

    db, files = exported
    con = connect(db, read_only=True)
    for problem, info in files.items():
        sched = VehicleSchedule.load(info["path"])
        assert sched.header["vehicle_id"] == "v1" and sched.header["problem"] == problem
        assert sched.header["network_fingerprint"] == "osm:test-1"
        rows = con.execute("SELECT origin_segment_id, hour, a_kwh, e_kwh, breakpoints FROM schedules "
                           "WHERE problem = ?", [problem]).fetchall()
        assert info["rows"] == len(rows) == 7 * 24
        for s, h, a, c, bp in rows:
            for E in (-0.01, 0.0, 0.004, 0.02, 0.05, 0.3):
                want = x_closed_form(a, c, E)
                assert sched.x(s, E, h) == pytest.approx(want, abs=1e-12)
                if problem == "robust":  # the breakpoints column says the same
                    assert interpolate([tuple(p) for p in bp], E) == pytest.approx(want, abs=1e-12)
    con.close()


def test_export_default_is_the_policy_and_problems_choose_schedules(exported, kerb, tmp_path):
    db, _ = exported
    cp = kerb("export", "--vehicle", "v1", "--out", str(tmp_path / "p.kerb"), "--json", db=db)
    assert cp.returncode == 0, cp.stderr
    res = json.loads(cp.stdout)
    assert res["problem"] == "policy" and res["kind"] == "trie_policy"
    assert res["bytes"] == (tmp_path / "p.kerb").stat().st_size
    cp = kerb("export", "--vehicle", "v1", "--out", str(tmp_path / "x.kerb"), "--problem", "expected", "--json", db=db)
    assert cp.returncode == 0, cp.stderr
    assert json.loads(cp.stdout)["bytes"] == (tmp_path / "x.kerb").stat().st_size
    cp = kerb("export", "--vehicle", "v1", "--out", str(tmp_path / "y.kerb"), "--problem", "flow", db=db)
    assert cp.returncode == 2 and "flow" in cp.stderr and "Traceback" not in cp.stderr


def _lookup(kerb, path, pub, *extra):
    return kerb("vehicle", "lookup", str(path), "--public-key", str(pub), "--segment", "s1", "--remaining-kwh",
                "0.02", "--hour", "9", *extra)


def test_cli_lookup_and_refusals(exported, kerb, tmp_path):
    _, files = exported
    good, pub = files["expected"]["path"], files["expected"]["pub"]
    cp = _lookup(kerb, good, pub, "--json")
    assert cp.returncode == 0, cp.stderr
    assert 0.0 <= json.loads(cp.stdout)["x"] <= 1.0
    raw = open(good, "rb").read()
    cases = {
        "truncated": raw[:-7],
        "altered": raw[:-20] + bytes([raw[-20] ^ 0x01]) + raw[-19:],
        "header altered": raw.replace(b'"vehicle_id":"v1"', b'"vehicle_id":"v2"'),
        "not a kerb schedule": b"hello\n",
    }
    for word, blob in cases.items():
        p = tmp_path / "bad.kerb"
        p.write_bytes(blob)
        cp = _lookup(kerb, p, pub)
        assert cp.returncode == 2, word
        assert word in cp.stderr and "Traceback" not in cp.stderr, (word, cp.stderr)
    cp = kerb("vehicle", "lookup", good, "--public-key", pub, "--segment", "zz", "--remaining-kwh", "0.1", "--hour", "1")
    assert cp.returncode == 2 and "zz" in cp.stderr


def test_lookup_imports_nothing_heavy(exported):
    _, files = exported
    code = (
        "import sys\n"
        "from cli.main import main\n"
        f"sys.argv = ['kerb', 'vehicle', 'lookup', {files['robust']['path']!r}, '--segment', 's2',"
        f" '--public-key', {files['robust']['pub']!r},"
        " '--remaining-kwh', '0.03', '--hour', '4']\n"
        "try:\n    main()\nexcept SystemExit as e:\n    assert not e.code, e.code\n"
        "heavy = [m for m in ('numpy', 'pandas', 'duckdb', 'highspy', 'scipy', 'pipeline.plan', 'pipeline.db')"
        " if m in sys.modules]\n"
        "print('HEAVY', heavy)\n"
    )
    cp = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO)
    assert cp.returncode == 0, cp.stderr
    assert "HEAVY []" in cp.stdout, cp.stdout


def test_vehicle_module_is_stdlib_only():
    import ast

    for name in ("vehicle", "vehicle_payload", "payload", "packing"):  # the loader, its payload reader
        tree = ast.parse((REPO / "pipeline" / f"{name}.py").read_text())
        mods = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
        mods |= {n.module.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
        assert mods <= set(sys.stdlib_module_names) | {"__future__", "pipeline"}, (name, mods)
    for name in ("carfile", "keys", "safeio"):  # what the car copies with it: stdlib + cryptography
        tree = ast.parse((REPO / "pipeline" / f"{name}.py").read_text())
        mods = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
        mods |= {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
        assert {m.split(".")[0] for m in mods} <= set(sys.stdlib_module_names) | {"__future__", "pipeline",
                                                                                "cryptography"}, mods
        assert {m for m in mods if m.startswith("pipeline")} <= {"pipeline.carfile", "pipeline.keys",
                                                                 "pipeline.safeio", "pipeline.errors"}, mods
