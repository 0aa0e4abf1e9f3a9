"""Mine and plan on Dask: the same tables as the serial path (issue #9).

Two vehicles with synthetic traces (GPS + HV-battery signals) on the real Helsinki network:
the whole nightly with 1 worker (serial, no Dask) and with 2 workers (one local cluster shared
by match, mine and plan) must give identical table checksums; ``mine`` / ``plan`` against an
existing scheduler (``scheduler=ADDR``) with small origin batches must equal the serial rows.
"""

from __future__ import annotations

import shutil

import duckdb
import pytest

from pipeline.db import connect
from pipeline.errors import KerbError
from pipeline.nightly.batch import run_nightly
from pipeline.nightly.state import table_checksums
from tests.nightly_fixtures import batch_config, db_checksums, write_ved_day
from tests.support import run_kerb


@pytest.fixture(scope="module")
def fleet(tmp_path_factory, helsinki_network, helsinki_pbf):
    root = tmp_path_factory.mktemp("nightly_dask")
    con = connect(helsinki_network, read_only=True)
    for v, seeds in (("car1", [1, 2, 3]), ("car2", [4, 5, 6, 7])):
        write_ved_day(con, root / "inbox" / v, seeds, day=1, vehicle=v)
    con.close()
    cfg = batch_config(root, helsinki_pbf, ["car1", "car2"], ["expected", "robust"])
    out = {}
    for tag, workers in (("w1", 1), ("w2", 2)):
        db = root / f"{tag}.duckdb"
        shutil.copyfile(helsinki_network, db)
        out[tag] = (db, run_nightly(cfg, db, workers=workers))
    return out


def test_nightly_one_and_two_workers_identical_tables(fleet):
    (db1, r1), (db2, r2) = fleet["w1"], fleet["w2"]
    assert not r1.get("errors") and not r2.get("errors")
    assert set(r2["steps"]["mine"]) >= {"car1", "car2"} and set(r2["steps"]["plan"]) == {"car1", "car2"}
    s1, s2 = db_checksums(db1), db_checksums(db2)
    for t in ("matched_segments", "routes", "transitions", "segment_energy", "segment_flow", "schedules"):
        assert not s1[t].startswith("0:"), f"{t} is empty: the comparison would prove nothing"
    assert s1 == s2, [t for t in s1 if s1[t] != s2.get(t)]


def test_two_worker_nightly_writer_leaves_the_workers_their_cores(fleet):
    """Beside 2 local workers the writer's DuckDB runs on the cores they leave; serial keeps the default."""
    import os

    default = duckdb.connect(":memory:").execute("SELECT current_setting('threads')").fetchone()[0]
    assert fleet["w1"][1]["writer_threads"] == default
    assert fleet["w2"][1]["writer_threads"] == max(1, len(os.sched_getaffinity(0)) - 2)


@pytest.fixture(scope="module")
def scheduler():
    from dask.distributed import LocalCluster

    cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None, silence_logs=40)
    yield cluster.scheduler_address
    cluster.close()


def test_two_worker_nightly_plans_the_closed_form_problems_here(fleet):
    """Problem 1 (closed form) is planned in the writer, Problem 2 (LPs) on the cluster."""
    db2, _ = fleet["w2"]
    con = duckdb.connect(str(db2), read_only=True)
    try:
        runs = {p: (w, s) for p, w, s in con.execute(
            "SELECT params->>'problem', params->>'workers', params->>'scheduler' FROM runs WHERE stage = 'plan'"
        ).fetchall()}
    finally:
        con.close()
    assert runs["expected"] == ("1", None)
    assert runs["robust"][1] is not None and runs["robust"][1].startswith("tcp://")


def test_mine_and_plan_on_an_existing_scheduler_equal_serial(fleet, scheduler, tmp_path, monkeypatch):
    from pipeline.mine import stage as mine_stage
    from pipeline.mine.stage import mine
    from pipeline.plan import stage as plan_stage

    submitted = []  # the vehicles in the order their mine tasks went to the cluster
    real = mine_stage.iter_ordered

    def spy(client, fn, items, *args, **kw):
        def record():
            for item in items:
                submitted.append(item[0])
                yield item
        return real(client, fn, record(), *args, **kw)

    monkeypatch.setattr(mine_stage, "iter_ordered", spy)

    monkeypatch.setattr(plan_stage, "ORIGIN_BATCH", 7)  # many batches per vehicle, joined in order
    src = fleet["w1"][0]
    dbs = []
    for tag in ("serial", "dask"):
        dbs.append(tmp_path / f"{tag}.duckdb")
        shutil.copyfile(src, dbs[-1])
    serial, dask = connect(dbs[0]), connect(dbs[1])
    try:
        a = mine(serial, order=2)
        b = mine(dask, order=2, scheduler=scheduler)
        sizes = dict(dask.execute("SELECT vehicle_id, count(*) FROM matched_segments GROUP BY ALL").fetchall())
        assert len(set(sizes.values())) == len(sizes) == 2 and submitted == sorted(sizes, key=lambda v: -sizes[v])
        assert submitted != sorted(submitted)  # largest first is not the vehicle order here
        assert (a["routes"], a["transitions"], a["trips"]) == (b["routes"], b["transitions"], b["trips"]) and a["routes"]
        for problem in ("expected", "robust", "flow"):
            pa = plan_stage.plan(serial, problem=problem)
            pb = plan_stage.plan(dask, problem=problem, scheduler=scheduler)
            assert pa["rows"] == pb["rows"] > 0
            assert max(v["origins"] for v in pb["vehicles"].values()) > 7
        sa, sb = table_checksums(serial), table_checksums(dask)
    finally:
        serial.close()
        dask.close()
    assert sa == sb, [t for t in sa if sa[t] != sb.get(t)]


def test_unreachable_scheduler_is_one_error(fleet, tmp_path):
    from pipeline.mine.stage import mine
    from pipeline.plan.stage import plan

    db = tmp_path / "x.duckdb"
    shutil.copyfile(fleet["w1"][0], db)
    con = connect(db)
    try:
        with pytest.raises(KerbError, match="--scheduler tcp://127.0.0.1:9: cannot connect"):
            mine(con, scheduler="tcp://127.0.0.1:9")
        with pytest.raises(KerbError, match="--scheduler"):
            plan(con, scheduler="tcp://127.0.0.1:9")
        with pytest.raises(KerbError, match="--workers 0"):
            mine(con, workers=0)
    finally:
        con.close()


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def external_cluster(tmp_path_factory):
    """A real ``dask scheduler`` and two ``dask worker`` processes on 127.0.0.1 (stopped at teardown)."""
    import os
    import subprocess
    import sys
    import time
    from pathlib import Path

    from dask.distributed import Client

    dask_cli = [str(Path(sys.executable).with_name("dask"))]
    root = tmp_path_factory.mktemp("cluster")
    addr = f"tcp://127.0.0.1:{_free_port()}"
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]), KERB_PROGRESS="0")
    logs = []
    procs = []

    def start(args, name):
        log = open(root / f"{name}.log", "w")
        logs.append(log)
        procs.append(subprocess.Popen(dask_cli + args, stdout=log, stderr=subprocess.STDOUT, env=env, cwd=root))

    try:
        start(["scheduler", "--host", "127.0.0.1", "--port", addr.rsplit(":", 1)[1], "--no-dashboard"], "scheduler")
        for k in range(2):
            start(["worker", addr, "--host", "127.0.0.1", "--nthreads", "1", "--no-dashboard", "--name", f"w{k}",
                   "--local-directory", str(root / f"w{k}")], f"worker{k}")
        t0 = time.monotonic()
        with Client(addr, timeout=60) as c:
            c.wait_for_workers(2, timeout=120)
        yield {"address": addr, "startup_s": time.monotonic() - t0}
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        for log in logs:
            log.close()


def test_nightly_cli_on_an_external_cluster_equals_serial(fleet, external_cluster, helsinki_network, tmp_path):
    """``kerb nightly --scheduler ADDR`` against real scheduler/worker processes: same tables as serial."""
    import json

    db1 = fleet["w1"][0]
    db = tmp_path / "cluster.duckdb"
    shutil.copyfile(helsinki_network, db)  # the serial run's starting point
    cp = run_kerb("nightly", "--config", str(db1.parent / "kerb.toml"), "--scheduler", external_cluster["address"],
                  "--json", db=db, timeout=300)
    assert cp.returncode == 0, cp.stderr
    out = json.loads(cp.stdout)
    assert not out.get("errors") and set(out["steps"]["plan"]) == {"car1", "car2"}
    from dask.distributed import Client

    with Client(external_cluster["address"], timeout=30) as c:  # the cluster ran the parsing and matching
        prefixes = c.run_on_scheduler(lambda dask_scheduler: sorted(dask_scheduler.task_prefixes))
    assert "parse_files" in prefixes and len(prefixes) >= 3, prefixes
    s1, s2 = db_checksums(db1), db_checksums(db)
    assert not s1["gps_points"].startswith("0:") and not s1["schedules"].startswith("0:")
    assert s1 == s2, [t for t in s1 if s1[t] != s2.get(t)]


def test_policy_knowledge_built_on_a_worker_equals_in_process(fleet):
    """The export's policy from a worker's private copy of the vehicle's rows (knowledge, policy,
    payload with its geometry section) is the one ``from_tables`` + ``prepare_policy`` build on
    the database; and the 2-worker nightly (which exports from it) wrote the same policy
    payloads as the serial one."""
    from pipeline.nightly.cluster_export import fleet_rows, knowledge_task, vehicle_rows
    from pipeline.plan.knowledge import from_tables
    from pipeline.plan.vehicle_file import PreparedPolicy, prepare_policy

    (db1, r1), (_, r2) = fleet["w1"], fleet["w2"]
    con = duckdb.connect(str(db1), read_only=True)
    try:
        shared = fleet_rows(con)
        for v in ("car1", "car2"):
            a, b = prepare_policy(con, from_tables(con, v)), knowledge_task(vehicle_rows(con, v), shared)
            assert isinstance(b, PreparedPolicy), b
            assert a.geometry is not None and a.geometry == b.geometry  # the network rode along
            assert len(a.policy.trie.seg) > 0 and a.policy.trie.seg == b.policy.trie.seg
            assert a.policy.params == b.policy.params and a.sizes == b.sizes
            assert a.body == b.body  # every block: trie, costs, thresholds, fallback, geometry
    finally:
        con.close()
    for v in ("car1", "car2"):
        e1, e2 = r1["steps"]["export"][f"{v}/policy"], r2["steps"]["export"][f"{v}/policy"]
        assert e1["nodes"] > 0 and e1["payload_sha256"] == e2["payload_sha256"]
