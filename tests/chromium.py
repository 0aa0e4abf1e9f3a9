"""Headless Chromium for report tests: a screenshot and the page's console errors.

Skips the calling test with a reason when Debian's ``chromium`` is not installed (CI need not
have it). Console messages are read from Chromium's own log (``--enable-logging=stderr``):
lines ``CONSOLE(n)`` carry what the page printed, and an uncaught exception or a failed load
is logged there too.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import tempfile
from pathlib import Path

import pytest

FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--hide-scrollbars", "--enable-logging=stderr", "--v=0", "--virtual-time-budget=5000"]

_CONSOLE = re.compile(r":(INFO|WARNING|ERROR):CONSOLE[:(]\d+\)?\] \"(.*)\", source: (.*)")


def chromium() -> str:
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        pytest.skip("headless Chromium not installed (Debian: apt-get install chromium)")
    return exe


def render(page: Path, png: Path, size: str = "1280,2000") -> tuple[Path, list[str]]:
    """Screenshot ``page`` into ``png``; returns (png, console errors/warnings of the page)."""
    exe = chromium()
    png.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="kerb_chromium_") as prof:
        cp = subprocess.run([exe, *FLAGS, f"--user-data-dir={prof}", f"--screenshot={png}",
                             f"--window-size={size}", page.resolve().as_uri()],
                            capture_output=True, text=True, timeout=120)
    errors = []
    for line in (cp.stderr or "").splitlines():
        m = _CONSOLE.search(line)
        if m:
            errors.append(f"{m.group(1)}: {m.group(2)} ({m.group(3)})")
        elif "Failed to load resource" in line or "Uncaught" in line:
            errors.append(line.strip())
    assert png.exists(), f"chromium wrote no screenshot: {cp.stderr[-500:]}"
    return png, errors
