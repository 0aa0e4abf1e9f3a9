"""The nightly's stage wiring (``pipeline/nightly/stages.py``): stages imported directly, every
option passed by name to a parameter the stage declares, and ``export_ok`` judging the file with
the vehicle loader."""

from __future__ import annotations

import ast
import inspect
from datetime import datetime, timedelta, timezone
from types import SimpleNamespace

from pipeline.keys import init_keys, load_private_key
from pipeline.nightly import stages
from tests.hostile import sample_export
from tests.support import REPO


def test_every_stage_call_passes_only_declared_options():
    """A stage that renames or drops an option fails this test (and the call), not silently."""
    tree = ast.parse((REPO / "pipeline" / "nightly" / "stages.py").read_text())
    calls = 0
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name):
            fn = getattr(stages, node.func.id, None)
            module = getattr(fn, "__module__", "") or ""
            if not callable(fn) or module == stages.__name__ or not module.startswith("pipeline."):
                continue
            params = inspect.signature(fn).parameters
            assert not any(p.kind is p.VAR_KEYWORD for p in params.values()), f"{module}.{node.func.id} takes **kwargs"
            for kw in node.keywords:
                assert kw.arg in params, f"line {node.lineno}: {module}.{node.func.id} has no option {kw.arg!r}"
            calls += 1
    assert calls >= 12  # network, 3 x ingest, 2 batches, density x 2, match, mine, plan, validate, export


def _cfg(key=None):
    return SimpleNamespace(export_key=key)


def test_export_ok_is_the_vehicle_loaders_verdict(tmp_path):
    keys = init_keys(tmp_path / "keys")
    sk = load_private_key(keys["private_key"])
    good = sample_export(tmp_path, key=sk)
    assert stages.export_ok(good, _cfg(keys["private_key"]))
    assert stages.export_ok(good, _cfg())  # no key configured: any intact file will do

    assert not stages.export_ok(tmp_path / "missing.kerb", _cfg())
    data = bytearray(good.read_bytes())
    data[-1] ^= 0xFF  # one payload byte flipped: the loader refuses it, so the nightly writes it again
    (tmp_path / "tampered.kerb").write_bytes(bytes(data))
    assert not stages.export_ok(tmp_path / "tampered.kerb", _cfg())
    (tmp_path / "junk.kerb").write_bytes(b"not a schedule file")
    assert not stages.export_ok(tmp_path / "junk.kerb", _cfg())

    other = init_keys(tmp_path / "other")
    assert not stages.export_ok(good, _cfg(other["private_key"]))  # signed with another key


def test_export_ok_wants_a_fresh_file(tmp_path):
    old = sample_export(tmp_path, valid_days=10, now=datetime.now(timezone.utc) - timedelta(days=6))
    young = sample_export(tmp_path, valid_days=10, now=datetime.now(timezone.utc) - timedelta(days=4), name="y.kerb")
    assert not stages.export_ok(old, _cfg())   # more than half of its validity gone
    assert stages.export_ok(young, _cfg())
