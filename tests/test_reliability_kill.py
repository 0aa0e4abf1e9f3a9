"""Reliability of the nightly batch on a small simulated Helsinki inbox (real CLI, real processes).

- ``kill -9`` at random moments during ``kerb nightly`` (each kill followed by a rerun), then
  every table's checksum (run log and volatile columns excluded, see
  :data:`pipeline.nightly.state.VOLATILE_COLUMNS`) equals an uninterrupted run's;
- the same inbox file delivered twice under another name is ingested once;
- a tampered export is refused by the vehicle loader and rewritten by the next batch;
- ``kerb runs`` / ``kerb predict`` / ``kerb schedule show`` issued repeatedly while a nightly
  runs: none fails (they answer from the snapshot).

These need a simulated drive history (SUMO), so they are marked ``slow``:
``KERB_SLOW=1 KERB_KILLS=20 .venv/bin/python -m pytest -q tests/test_reliability_kill.py``
(``KERB_KILLS`` = kills, default 20; about 15-30 min on a busy 2-core machine). Figures go to
``reliability_kill.json`` in the session's temporary folder.
"""

from __future__ import annotations

import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import duckdb
import pytest

from pipeline.nightly.state import table_checksums
from tests.support import REPO

#: Long (SUMO simulation, many batches): skipped in the default run so that CI stays fast.
pytestmark = pytest.mark.slow

KILLS = int(os.environ.get("KERB_KILLS", "20"))


def _nightly_cmd(db: Path, cfg: Path) -> list[str]:
    return [sys.executable, "-m", "cli.main", "--db", str(db), "--json", "nightly", "--config", str(cfg)]


def _env() -> dict:
    return dict(os.environ, KERB_PROGRESS="0")


def _run(db: Path, cfg: Path, timeout: float = 1200) -> tuple[dict, float]:
    t0 = time.perf_counter()
    cp = subprocess.run(_nightly_cmd(db, cfg), capture_output=True, text=True, cwd=REPO, env=_env(), timeout=timeout)
    assert cp.returncode == 0, cp.stderr[-3000:]
    return json.loads(cp.stdout), time.perf_counter() - t0


def _checksums(db: Path) -> dict:
    """Table checksums; empty tables are left out (a table another stage's DDL added since is not a difference)."""
    con = duckdb.connect(str(db), read_only=True)
    try:
        return {t: v for t, v in table_checksums(con).items() if not v.startswith("0:")}
    finally:
        con.close()


@pytest.fixture(scope="module")
def figures(tmp_path_factory) -> Path:
    """The JSON file the figures of this module go to (under the session's temporary folder)."""
    return tmp_path_factory.getbasetemp() / "reliability_kill.json"


def _record(out: Path, key: str, value) -> None:
    old = json.loads(out.read_text()) if out.exists() else {}
    old[key] = value
    out.write_text(json.dumps(old, indent=2, sort_keys=True, default=str))


@pytest.fixture(scope="module")
def inbox(tmp_path_factory):
    """A small simulated inbox and a template DB holding only the built network."""
    from pipeline.nightly.batch import run_nightly
    from pipeline.nightly.demo import helsinki_pbf, simulate_inbox, write_config

    root = tmp_path_factory.mktemp("kill")
    cfg = write_config(root / "work", helsinki_pbf(), "car1", validate_trips=0, density="edgedata")
    template = root / "template.duckdb"
    run_nightly(cfg, template)                      # builds the network; the inbox is empty
    sim_dir = root / "sim"
    simulate_inbox(template, sim_dir, "car1", trips=10, days=3, persons_per_day=300)
    return {"root": root, "cfg": cfg, "template": template, "sim": sim_dir,
            "inbox": cfg.parent / "inbox" / "car1"}


def _fill_inbox(inbox: dict, parts=("gps", "can", "pedestrians")) -> None:
    dst = inbox["inbox"]
    shutil.rmtree(dst, ignore_errors=True)
    dst.mkdir(parents=True)
    for part in parts:
        shutil.copytree(inbox["sim"] / part, dst / part)


def _fresh_db(inbox: dict, name: str) -> Path:
    db = inbox["root"] / f"{name}.duckdb"
    for p in inbox["root"].glob(f"{name}*"):
        if p.is_dir():
            shutil.rmtree(p)
        else:
            p.unlink()
    shutil.copyfile(inbox["template"], db)
    # The SUMO net path stored in network_meta stays the template's: share its artefact folder.
    return db


def test_kill9_during_nightly_then_rerun_equals_uninterrupted(inbox, figures):
    _fill_inbox(inbox)
    exports = inbox["cfg"].parent / "exports"
    shutil.rmtree(exports, ignore_errors=True)
    base = _fresh_db(inbox, "base")
    out, t_full = _run(base, inbox["cfg"])
    want = _checksums(base)
    assert want["schedules"].split(":")[0] != "0", "the uninterrupted run planned nothing"
    _, t_noop = _run(base, inbox["cfg"])            # nothing new: the no-op batch
    assert _checksums(base) == want

    rng = random.Random(20261213)
    kills = rounds = 0
    diffs: list = []
    while kills < KILLS:
        rounds += 1
        shutil.rmtree(exports, ignore_errors=True)
        db = _fresh_db(inbox, "killed")
        while kills < KILLS:
            p = subprocess.Popen(_nightly_cmd(db, inbox["cfg"]), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                 cwd=REPO, env=_env())
            # Within a third of a full run: each rerun resumes from what the killed ones committed,
            # so later kills of a round land in the later stages (match, mine, plan, export).
            time.sleep(rng.uniform(0.5, max(1.0, t_full / 3)))
            if p.poll() is not None:                  # finished before the kill: this round is complete
                break
            os.kill(p.pid, signal.SIGKILL)
            p.wait()
            kills += 1
        _run(db, inbox["cfg"])                        # the rerun that completes the work
        got = _checksums(db)
        diffs += [t for t in want if got.get(t) != want[t]]
        con = duckdb.connect(str(db), read_only=True)
        aborted = con.execute("SELECT count(*) FROM runs WHERE status = 'aborted'").fetchone()[0]
        con.close()
    _record(figures, "kill9", {"kills": kills, "rounds": rounds, "tables_compared": len(want),
                      "tables_differing": sorted(set(diffs)), "uninterrupted_s": round(t_full, 1),
                      "noop_rerun_s": round(t_noop, 1), "aborted_runs_last_round": aborted})
    assert not diffs, f"tables differ from the uninterrupted run after {kills} kills: {sorted(set(diffs))}"
    from pipeline.vehicle import load

    for f in exports.glob("*.kerb"):
        load(f)


def test_same_file_twice_and_tampered_export(inbox, figures):
    _fill_inbox(inbox)
    gps = sorted((inbox["inbox"] / "gps").glob("*.csv"))
    shutil.copyfile(gps[0], inbox["inbox"] / "gps" / ("again_" + gps[0].name))
    exports = inbox["cfg"].parent / "exports"
    shutil.rmtree(exports, ignore_errors=True)
    db = _fresh_db(inbox, "dup")
    _run(db, inbox["cfg"])
    con = duckdb.connect(str(db), read_only=True)
    n_files = con.execute("SELECT count(*) FROM ingested_files WHERE kind = 'gps'").fetchone()[0]
    dup_points = con.execute("SELECT count(*) - count(DISTINCT (vehicle_id, t)) FROM gps_points").fetchone()[0]
    con.close()
    assert n_files == len(gps) and dup_points == 0

    from pipeline.errors import KerbError
    from pipeline.vehicle import load

    f = next(exports.glob("*.kerb"))
    data = bytearray(f.read_bytes())
    data[-10] ^= 0x01
    f.write_bytes(bytes(data))
    with pytest.raises(KerbError):
        load(f)
    cp = subprocess.run([sys.executable, "-m", "cli.main", "vehicle", "lookup", str(f), "--segment", "x",
                         "--remaining-kwh", "1"], capture_output=True, text=True, cwd=REPO, env=_env())
    assert cp.returncode != 0 and "Traceback" not in cp.stderr
    _run(db, inbox["cfg"])                             # the next batch notices and rewrites it
    load(f)
    _record(figures, "duplicate_and_tamper", {"gps_files": len(gps), "delivered": len(gps) + 1, "ingested": n_files,
                                     "tampered_refused": True, "rewritten_by_next_batch": True})


def test_queries_during_a_nightly_never_fail(inbox, figures):
    # First batch on half the days, so there is a model to query; the second batch runs while we query.
    _fill_inbox(inbox, parts=("pedestrians",))
    days = sorted(p.name for p in (inbox["sim"] / "gps").glob("*.csv"))
    for part, ext in (("gps", ".csv"), ("can", ".log")):
        (inbox["inbox"] / part).mkdir()
        for name in days[: max(1, len(days) // 2)]:
            shutil.copyfile(inbox["sim"] / part / name.replace(".csv", ext), inbox["inbox"] / part / name.replace(".csv", ext))
    db = _fresh_db(inbox, "query")
    _run(db, inbox["cfg"])
    con = duckdb.connect(str(db), read_only=True)
    seg = con.execute("SELECT origin_segment_id FROM schedules ORDER BY origin_segment_id LIMIT 1").fetchone()[0]
    con.close()
    for part, ext in (("gps", ".csv"), ("can", ".log")):
        for name in days:
            dst = inbox["inbox"] / part / name.replace(".csv", ext)
            if not dst.exists():
                shutil.copyfile(inbox["sim"] / part / name.replace(".csv", ext), dst)
    writer = subprocess.Popen(_nightly_cmd(db, inbox["cfg"]), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                              text=True, cwd=REPO, env=_env())
    queries = [["runs", "--limit", "5"], ["predict", "--vehicle", "car1", "--segment", seg],
               ["schedule", "show", "--vehicle", "car1", "--segment", seg, "--budget-kwh", "0.5"]]
    import threading

    counts = {"issued": 0, "failed": 0, "from_snapshot": 0}
    errors: list = []
    lock = threading.Lock()

    def loop(k: int) -> None:   # three query processes at a time, back to back, while the batch runs
        i = k
        while writer.poll() is None:
            cp = subprocess.run([sys.executable, "-m", "cli.main", "--db", str(db), "--json", *queries[i % 3]],
                                capture_output=True, text=True, cwd=REPO, env=_env())
            i += 1
            with lock:
                counts["issued"] += 1
                counts["from_snapshot"] += "answering from snapshot" in cp.stderr
                if cp.returncode != 0:
                    counts["failed"] += 1
                    errors.append(cp.stderr.strip().splitlines()[-1:])

    threads = [threading.Thread(target=loop, args=(k,)) for k in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    issued, failed, from_snapshot = counts["issued"], counts["failed"], counts["from_snapshot"]
    assert writer.wait() == 0, writer.stderr.read()[-2000:]
    _record(figures, "queries_during_nightly", {"issued": issued, "failed": failed, "answered_from_snapshot": from_snapshot,
                                       "errors": errors[:5]})
    assert issued >= 3 and failed == 0, errors[:5]
