"""The issue's list of tracebacks and silent answers, each now one error line (or a warning):
config keys, `kerb solve` instances, NaN budgets, unknown segments, tiny segment lengths,
FIFOs and huge sparse files where a config or an instance is expected."""

from __future__ import annotations

import json

import pytest

from pipeline.errors import KerbError
from pipeline.nightly.config import load_config
from tests.nightly_fixtures import GOOD, write_config


@pytest.mark.parametrize("edit, word", [
    (lambda t, p: (p / "out").write_text("a file"), "export.folder: '"),
    (lambda t, p: (p / "pedsdir").mkdir() or t.replace('path = "peds/*.xml"', 'path = "pedsdir"'), "is a folder"),
    (lambda t, p: t.replace('osm = "city.osm"', 'osm = "city.osm"\nmax_segment_m = 1e-300'), "at least 5 m"),
    (lambda t, p: t.replace('id = "car1"', 'id = "car\\n1"'), "control character"),
    (lambda t, p: t.replace('id = "car1"', f'id = "{"x" * 100_000}"'), "characters long"),
    (lambda t, p: t + "key = \"nokey.pem\"\n", "export.key: file 'nokey.pem' does not exist"),
    (lambda t, p: t + "[ingest]\nmax_decompressed_mb = 0\n", "ingest.max_decompressed_mb: must be > 0"),
])
def test_config_problems_named(tmp_path, edit, word):
    text = edit(GOOD, tmp_path)
    cfg = write_config(tmp_path, text if isinstance(text, str) else GOOD)
    with pytest.raises(KerbError, match=word.replace("[", r"\[").replace("]", r"\]")):
        load_config(cfg)


def test_missing_density_file_is_said(tmp_path, helsinki_network, helsinki_pbf):
    import shutil

    from pipeline.nightly.batch import run_nightly

    db = tmp_path / "k.duckdb"
    shutil.copyfile(helsinki_network, db)
    cfg = write_config(tmp_path, GOOD.replace('osm = "city.osm"', f'osm = "{helsinki_pbf}"')
                 .replace('path = "peds/*.xml"', 'path = "peds/counts.csv"'))
    out = run_nightly(cfg, db)
    assert any("density[0]: no file matches" in w and "counts.csv" in w for w in out.get("warnings", [])), out


def test_config_and_instance_never_read_from_fifo_or_huge_file(tmp_path):
    import os

    from pipeline.plan.instance import load_instance

    fifo = tmp_path / "cfg.toml"
    os.mkfifo(fifo)
    sparse = tmp_path / "huge.json"
    with open(sparse, "wb") as f:
        f.truncate(20 * 1024 ** 3)
    for load in (load_config, load_instance):
        with pytest.raises(KerbError, match="FIFO"):
            load(fifo)
        with pytest.raises(KerbError, match="at most"):
            load(sparse)


def _instance(tmp_path, **over):
    inst = {"problem": "expected", "budget_kwh": 0.05, "origin": "r1",
            "routes": [{"id": "R1", "segments": ["r1", "r2"], "count": 3}],
            "segments": {"r1": {"energy_kwh": 0.02, "pedestrians": 50}, "r2": {"energy_kwh": 0.03, "pedestrians": 9}}}
    inst.update(over)
    p = tmp_path / "inst.json"
    p.write_text(json.dumps(inst))
    return p


def test_solve_refuses_overflowing_numbers(tmp_path, in_process):
    p = _instance(tmp_path)
    code, out, err = in_process("--json", "solve", str(p))
    assert code == 0 and json.loads(out)["status"] == "optimal", err
    p.write_text(p.read_text().replace('"budget_kwh": 0.05', '"budget_kwh": ' + "1" * 5001))
    code, _, err = in_process("solve", str(p))
    assert code == 2 and "integer of 5001 digits" in err and err.count("\n") == 1, err
    p = _instance(tmp_path, segments={"r1": {"energy_kwh": 1e308, "pedestrians": 1e308},
                                      "r2": {"energy_kwh": 0.03, "pedestrians": 9}})
    code, _, err = in_process("solve", str(p))
    assert code == 2 and "must be at most 1e+12" in err, err


def test_nan_budget_unknown_segment_tiny_segment_length(tmp_path, helsinki_pbf, fill_tables, in_process):
    from pipeline.db import connect
    from pipeline.plan.stage import plan

    db = tmp_path / "k.duckdb"
    con = connect(db)
    fill_tables(con)
    plan(con, "v1", "expected")
    con.close()
    base = ["--db", str(db), "schedule", "show", "--vehicle", "v1", "--segment", "s1", "--hour", "8", "--budget-kwh"]
    assert in_process(*base, "0.02")[0] == 0
    code, _, err = in_process(*base, "nan")
    assert code == 2 and "--budget-kwh must be a finite number" in err
    code, _, err = in_process("--db", str(db), "predict", "--vehicle", "v1", "--segment", "nowhere")
    assert code == 2 and "'nowhere' is not on any mined route" in err, err
    code, _, err = in_process("--db", str(tmp_path / "n.duckdb"), "network", "build", str(helsinki_pbf),
                               "--max-segment-m", "0.05")
    assert code == 2 and "--max-segment-m: must be a length of at least 5 m" in err, err
