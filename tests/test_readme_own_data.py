"""The README's "Your own data in a few commands" block, run literally: parsed from README.md,
executed with bash in a fresh folder holding Helsinki as ``city.osm.pbf`` and simulated logs
in ``logs/``, so that the README cannot drift from the code.

Slow (network build, SUMO drives, a nightly with validation): ``KERB_SLOW=1``.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys

import duckdb
import pytest

from tests.support import REPO, run_kerb

SECTION = "## Your own data in a few commands"


def readme_block() -> str:
    """The first ```sh block of the README section."""
    text = (REPO / "README.md").read_text()
    assert SECTION in text, f"README.md has no section {SECTION!r}"
    body = text.split(SECTION, 1)[1].split("\n## ", 1)[0]
    m = re.search(r"```sh\n(.*?)```", body, re.S)
    assert m, "the README section has no ```sh block"
    return m.group(1)


def commands(block: str) -> list[str]:
    """Top-level commands of a shell block (a heredoc's body belongs to its command)."""
    out, end = [], None
    for line in block.splitlines():
        if end is not None:
            if line.strip() == end:
                end = None
            continue
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        out.append(line)
        m = re.search(r"<<-?\s*'?\"?(\w+)", line)
        if m:
            end = m.group(1)
    return out


def test_readme_block_is_at_most_six_commands_and_signs():
    cmds = commands(readme_block())
    assert 1 <= len(cmds) <= 6, cmds
    assert any(c.startswith("kerb nightly") for c in cmds)
    assert any(c.startswith("kerb keys init") for c in cmds), "the export is signed"


@pytest.mark.slow
def test_readme_commands_run_literally(tmp_path, helsinki_pbf):
    work = tmp_path / "mycity"
    work.mkdir()
    shutil.copyfile(helsinki_pbf, work / "city.osm.pbf")
    # The user's logs: simulated on the same city in a scratch database of its own.
    sim_db, sim = tmp_path / "sim" / "kerb.duckdb", tmp_path / "sim" / "out"
    sim_db.parent.mkdir()
    run_kerb("network", "build", str(work / "city.osm.pbf"), db=sim_db, check=True)
    run_kerb("simulate", "drives", "--vehicle", "car1", "--out", str(sim), "--trips", "8", "--days", "2",
             "--no-pedestrians", "--seed", "2", db=sim_db, check=True)
    logs = work / "logs"
    shutil.copytree(sim / "gps", logs / "gps")
    shutil.copytree(sim / "can", logs / "can")
    shutil.copyfile(sim / "kerb_phev.dbc", logs / "car.dbc")
    shutil.copyfile(sim / "kerb_phev_signals.toml", logs / "signals.toml")

    env = dict(os.environ, PATH=f"{os.path.dirname(sys.executable)}{os.pathsep}{os.environ['PATH']}",
               KERB_PROGRESS="0")
    env.pop("KERB_DB", None)
    cp = subprocess.run(["bash", "-euo", "pipefail", "-c", readme_block()], cwd=work, env=env,
                        capture_output=True, text=True, timeout=1200)
    assert cp.returncode == 0, f"README commands failed:\n{cp.stdout[-2000:]}\n{cp.stderr[-3000:]}"

    export = work / "exports" / "car1.expected.kerb"
    assert export.exists() and (work / "reports" / "car1" / "report.html").exists()
    con = duckdb.connect(str(work / "data" / "kerb.duckdb"), read_only=True)
    try:
        src = con.execute("SELECT source, count(*), max(persons) FROM pedestrian_density GROUP BY source").fetchall()
        seg, hour = con.execute("SELECT origin_segment_id, hour FROM schedules LIMIT 1").fetchone()
        matched = con.execute("SELECT count(DISTINCT trip_id) FROM matched_segments").fetchone()[0]
    finally:
        con.close()
    assert [s for s, _, _ in src] == ["osm"] and src[0][2] > 0, src
    assert matched >= 6
    # the car side: the signed file answers with the public key (and is refused without one)
    ok = run_kerb("--json", "vehicle", "lookup", str(export), "--public-key", str(work / "keys" / "kerb-signing.pub"),
                  "--segment", seg, "--remaining-kwh", "0.2", "--hour", str(hour))
    assert ok.returncode == 0, ok.stderr
    run_kerb("keys", "init", "--out-dir", str(tmp_path / "other"), check=True)
    foreign = run_kerb("vehicle", "lookup", str(export), "--public-key", str(tmp_path / "other" / "kerb-signing.pub"),
                       "--segment", seg, "--remaining-kwh", "0.2")
    assert foreign.returncode != 0, "a file signed with another key must be refused"
