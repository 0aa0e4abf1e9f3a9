"""``make demo`` is deterministic: two runs from scratch give the same table contents.

Slow (two SUMO simulations): ``KERB_SLOW=1 .venv/bin/python -m pytest -q tests/test_nightly_demo.py``.
"""

from __future__ import annotations

import shutil

import duckdb
import pytest

from pipeline.nightly.demo import build_demo
from pipeline.nightly.state import table_checksums

#: Long (SUMO simulation, many batches): skipped in the default run so that CI stays fast.
pytestmark = pytest.mark.slow


def _run(root, db) -> dict:
    shutil.rmtree(root.parent / "kerb.sumo", ignore_errors=True)
    for p in root.parent.glob("kerb*.duckdb*"):
        p.unlink()
    out = build_demo(root, db, trips=10, days=3, validate_trips=1)
    con = duckdb.connect(str(db), read_only=True)
    try:
        return out, table_checksums(con)
    finally:
        con.close()


def test_demo_twice_gives_identical_tables(tmp_path):
    root, db = tmp_path / "demo", tmp_path / "kerb.duckdb"
    out1, a = _run(root, db)
    out2, b = _run(root, db)
    assert a["schedules"].split(":")[0] != "0"
    assert (root / "exports" / "demo1.expected.kerb").exists()
    differ = sorted(t for t in set(a) | set(b) if a.get(t) != b.get(t))
    assert not differ, f"tables differ between two demo runs: {differ}"
