"""A pytest plugin that makes one pipeline function raise, to see which tests notice.

``KERB_INJECT_CRASH=pipeline.ingest.gps.read:read_gps python -m pytest -p tests.inject_crash -k ...``
replaces that function (in its own module and in every loaded module that imported it by name)
with one that raises ``RuntimeError`` — not a ``KerbError``, so a reader "crashes". A test that
still passes does not hold its own outcome. Used by hand; nothing in the suite loads it.
"""

from __future__ import annotations

import importlib
import os
import sys

import pytest


def _boom(*_args, **_kwargs):
    raise RuntimeError("injected crash (tests/inject_crash.py)")


@pytest.fixture(autouse=True)
def _inject_crash(monkeypatch):
    spec = os.environ.get("KERB_INJECT_CRASH")
    if spec:
        module, name = spec.split(":")
        original = getattr(importlib.import_module(module), name)
        for mod in list(sys.modules.values()):
            for attr, value in list(getattr(mod, "__dict__", {}).items()):
                if value is original:
                    monkeypatch.setattr(mod, attr, _boom)
    yield
