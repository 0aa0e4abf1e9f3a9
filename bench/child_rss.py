"""Run a child process and measure its own peak RSS.

Linux carries a process's peak RSS over fork/vfork + exec (``exec_mmap`` keeps the old memory's
high-water mark), so a child started straight from a large benchmark process reports the
benchmark's peak as its ``ru_maxrss``, and so does ``RUSAGE_CHILDREN``: four different network
builds all "peaked" at the parent's 1814 MB. GNU ``time`` in between is small, and the child it
forks starts from its few MB, so its ``%M`` is the child's own peak.
"""

from __future__ import annotations

import shutil
import subprocess
import tempfile
from pathlib import Path

TIME = shutil.which("time", path="/usr/bin:/bin")


def run_measured(cmd: list[str], **kwargs) -> tuple[subprocess.CompletedProcess, float | None]:
    """``subprocess.run(cmd, **kwargs)`` and the child's peak RSS in MB (None without GNU time)."""
    if TIME is None:
        return subprocess.run(cmd, **kwargs), None
    with tempfile.TemporaryDirectory(prefix="kerb-bench-rss-") as tmp:
        out = Path(tmp) / "maxrss_kb"
        cp = subprocess.run([TIME, "-f", "%M", "-o", str(out), *cmd], **kwargs)
        text = out.read_text().strip().splitlines() if out.exists() else []
    # GNU time writes "Command exited with non-zero status N" before %M when the child fails.
    return cp, (int(text[-1]) / 1024 if text and text[-1].isdigit() else None)


def mb(x: float | None) -> str:
    """A peak for printing ("n/a" without GNU time)."""
    return "n/a" if x is None else f"{x:.0f} MB"
