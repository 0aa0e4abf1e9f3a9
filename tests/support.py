"""Plain helpers the tests share: the repository's path, the real inputs in ``../shared`` and the
CLI in a subprocess.

A plain module, not a pytest plugin: ``conftest.py`` builds its ``kerb`` fixture on
:func:`run_kerb` (a test asks for ``kerb``; some still import ``run_kerb``, the same function), and
a test imports ``REPO`` or ``shared_path`` by name (``shared_path`` skips the calling test when its
file is absent, so it takes the file's parts as arguments). Pytest's
``conftest.py`` itself is never imported (``tests/test_structure.py`` holds that).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"


def shared_path(*parts: str) -> Path:
    """Path inside ../shared, skipping the calling test when it is absent."""
    p = SHARED.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"needs {p} (../shared is not present beside the repository)")
    return p


def run_kerb(*args: str, db: Path | None = None, check: bool = False, env: dict | None = None,
             timeout: float = 600) -> subprocess.CompletedProcess:
    """Run the real ``kerb`` CLI in a subprocess; returns the CompletedProcess (text)."""
    cmd = [sys.executable, "-m", "cli.main"]
    if db is not None:
        cmd += ["--db", str(db)]
    cmd += list(args)
    e = dict(os.environ, KERB_PROGRESS="0")
    if env:
        e.update(env)
    cp = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, env=e, timeout=timeout)
    if check and cp.returncode != 0:
        raise AssertionError(f"kerb {' '.join(args)} failed ({cp.returncode}):\n{cp.stderr}")
    return cp
