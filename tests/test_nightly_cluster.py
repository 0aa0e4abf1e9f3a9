"""The nightly's read-ahead (:mod:`pipeline.nightly.cluster_ingest`) on a real local Dask cluster.

GPS files and CAN logs are parsed / decoded on worker processes ahead of the writer, a few
files a task, in a bounded window; the batch ingest fed with those results writes the same
rows as the serial batch path.
"""

from __future__ import annotations

from types import SimpleNamespace

from pipeline.dask_pool import SharedCluster
from pipeline.db import connect
from pipeline.safeio import file_sha256
from tests.ingest_fixtures import T0, can_messages, drive, write_candump, write_csv


def _rows(con) -> dict:
    """Every ingest table's rows, without run ids (two databases number their runs alike, but
    that is not what is compared)."""
    out = {}
    for t in ("can_signals", "gps_points", "quarantine", "ingested_files", "trips"):
        cols = [c for (c,) in con.execute("SELECT column_name FROM information_schema.columns WHERE table_name = ? "
                                          "ORDER BY ordinal_position", [t]).fetchall() if c not in ("run_id", "ingested_at")]
        out[t] = sorted(con.execute(f"SELECT {', '.join(cols)} FROM {t}").fetchall(), key=repr)
    return out


def _inputs(tmp_path, db):
    logs = [write_candump(tmp_path / f"d{k}.log", can_messages(db, n_s=40, t0=T0 + 100 * k, ignition_off_after=35))
            for k in range(3)]
    gps = []
    for k in range(3):
        t, lat, lon, sp = drive(120, t0=T0 + 100 * k)
        gps.append(write_csv(tmp_path / f"g{k}.csv", t, lat, lon, sp))
    return gps, logs


def _ingest(con, ahead, todo, gps, logs, dbc, smap) -> tuple[dict, dict]:
    from pipeline.ingest.can.batch import ingest_can_batch
    from pipeline.ingest.gps.batch import ingest_gps_batch

    shas = {str(p): sha for _, _, new in todo for p, sha in new}
    got = ahead.take("gps", todo[0][2]) if ahead else None
    g = ingest_gps_batch(con, gps, vehicle="car", parsed=got, shas=shas)
    c = ingest_can_batch(con, logs, "car", dbc, smap, decoded=ahead.take("can", todo[1][2]) if ahead else None,
                         shas=shas)
    return g, c


def test_read_ahead_in_chunks_rows_equal_serial(tmp_path, bus, monkeypatch):  # noqa: F811
    """Files parsed on the workers a chunk at a time, inside a bounded window: each file once,
    and the same rows as the serial batch path."""
    from pipeline.nightly import cluster_ingest

    dbc, smap, db = bus
    gps, logs = _inputs(tmp_path, db)
    v = SimpleNamespace(vehicle_id="car", dbc=dbc, signals=smap)
    todo = [(v, "gps", [(p, file_sha256(p)) for p in gps]), (v, "can", [(p, file_sha256(p)) for p in logs])]
    monkeypatch.setattr(cluster_ingest, "PARSE_AHEAD_FILES", 4)
    monkeypatch.setattr(cluster_ingest, "CHUNK_FILES", 2)
    cluster = SharedCluster(2, None)
    cluster.start()
    try:
        ahead = cluster_ingest.Ahead(cluster, todo)
        # chunks gps[0:2], gps[2:3], can[0:2], can[2:3]; the window (4 files) holds the first three
        assert [len(shas) for _, shas, _ in ahead.chunks] == [2, 1, 2, 1] and ahead.tasks == 3
        con = connect(tmp_path / "cluster.duckdb")
        g, c = _ingest(con, ahead, todo, gps, logs, dbc, smap)
        assert g["files_ingested"] == 3 and c["files_ingested"] == 3 and not c["errors"] and not g["errors"]
        assert not ahead.futures and ahead.files_on_cluster == 6 and ahead.tasks == 4
        rows = _rows(con)
        con.close()
        # A delivery larger than the window: taking it submits its remaining chunks at once.
        monkeypatch.setattr(cluster_ingest, "PARSE_AHEAD_FILES", 1)
        monkeypatch.setattr(cluster_ingest, "CHUNK_FILES", 1)
        ahead = cluster_ingest.Ahead(cluster, todo)
        assert ahead.tasks == 1
        got = ahead.take("gps", todo[0][2])
        assert sorted(got) == sorted(sha for _, sha in todo[0][2]) and not any(isinstance(r, str) for r in got.values())
    finally:
        cluster.close()
    con = connect(tmp_path / "serial.duckdb")
    _ingest(con, None, todo, gps, logs, dbc, smap)
    serial_rows = _rows(con)
    con.close()
    assert rows == serial_rows
    assert serial_rows["can_signals"] and serial_rows["gps_points"] and len(serial_rows["ingested_files"]) == 6


def test_local_workers_yield_to_the_writer_and_keep_glibc_defaults():
    """A local cluster's workers run below the writer's CPU priority and without Dask's
    MALLOC_TRIM_THRESHOLD_ (which made CAN decoding ~1.5x slower on a worker)."""
    import os

    from pipeline.dask_pool import local_cluster

    def probe():
        import os

        return (os.getpriority(os.PRIO_PROCESS, 0), os.environ.get("MALLOC_TRIM_THRESHOLD_"),
                {os.getpriority(os.PRIO_PROCESS, int(t)) for t in os.listdir("/proc/self/task")})

    from dask.distributed import Client

    mine = os.getpriority(os.PRIO_PROCESS, 0)
    with local_cluster(1) as cluster, Client(cluster) as client:
        ((nice, trim, threads),) = client.run(probe).values()
    assert nice >= min(19, mine + 10) and threads == {nice} and trim is None
    assert os.getpriority(os.PRIO_PROCESS, 0) == mine  # the writer itself is untouched


def test_writer_threads_are_the_cores_local_workers_leave(monkeypatch):
    import duckdb
    import pytest

    from pipeline import dask_pool
    from pipeline.dask_pool import beside_workers, writer_threads

    monkeypatch.setattr(dask_pool.os, "sched_getaffinity", lambda pid: set(range(8)))
    assert writer_threads(2, None) == 6 and writer_threads(8, None) == 1 and writer_threads(12, None) == 1
    assert writer_threads(1, None) is None  # serial: nothing else runs here
    assert writer_threads(4, "tcp://10.0.0.1:8786") is None  # the workers are another machine's
    con = duckdb.connect(":memory:")
    con.execute("SET threads = 3")

    def threads():
        return con.execute("SELECT current_setting('threads')").fetchone()[0]

    with beside_workers(con, 1, None):
        assert threads() == 3
    with pytest.raises(RuntimeError, match="stage failed"), beside_workers(con, 2, None):
        assert threads() == 6
        raise RuntimeError("stage failed")
    assert threads() == 3  # restored, also when the block fails


def test_shared_cluster_stops_in_background_and_close_waits():
    """The nightly's last writes overlap the workers' exit: the thread stops the cluster, close() waits."""
    from distributed.core import Status

    serial = SharedCluster(1, None)
    serial.close_in_background()
    assert serial._closing is None  # serial: nothing to stop
    cluster = SharedCluster(2, None)
    cluster.start()
    cluster.client()  # the batch's own client, closed by the thread too
    local = cluster._cluster
    assert local.status == Status.running
    try:
        cluster.close_in_background()
        thread = cluster._closing.thread
        thread.join(timeout=120)
        assert not thread.is_alive() and local.status == Status.closed  # stopped before close() is called
    finally:
        cluster.close()
    assert cluster._cluster is None and cluster._client is None and cluster._closing is None


def test_no_cluster_submits_nothing():
    from pipeline.nightly.cluster_ingest import Ahead

    v = SimpleNamespace(vehicle_id="car", dbc="x.dbc", signals=None)
    ahead = Ahead(SharedCluster(1, None), [(v, "gps", [("a.csv", "0" * 64)])])
    assert ahead.futures == {} and ahead.tasks == 0 and ahead.take("gps", [("a.csv", "0" * 64)]) == {}


def test_policies_submitted_ahead_are_used_unless_their_inputs_changed(monkeypatch):
    """The export uses a policy submitted before the plan step when its fingerprint is unchanged,
    and submits again the one whose inputs changed since (and nothing for non-policy exports)."""
    from pipeline.export.stage import POLICY
    from pipeline.nightly import cluster_export

    submitted: list[list[str]] = []
    events: list[tuple[str, str]] = []

    def fake_submit(client, con, vehicles):
        submitted.append([])
        for v in vehicles:
            submitted[-1].append(v)
            events.append(("submit", v))
        return {v: (v, len(submitted)) for v in submitted[-1]}  # stands for a future

    def jobs(rows):
        for row in rows:
            events.append(("job", row[0]))
            yield row

    monkeypatch.setattr(cluster_export, "submit_knowledge", fake_submit)
    cluster = SimpleNamespace(client=lambda: "client")
    ahead = cluster_export.PolicyAhead()
    ahead.submit(cluster, None, jobs([("a", POLICY, "a/p", "fa", None)]))
    assert submitted == []  # one policy: left to the export step, in process
    ahead.submit(cluster, None, jobs([("a", POLICY, "a/p", "fa", None), ("b", POLICY, "b/p", "fb", None),
                                      ("x", "expected", "x/e", "fx", None), ("c", POLICY, "c/p", "fc0", None)]))
    assert submitted == [["a", "b", "c"]]
    # streamed: a and b went to the workers before the later jobs were even fingerprinted
    assert events.index(("submit", "b")) < events.index(("job", "x")) < events.index(("submit", "c"))
    jobs = [("a", POLICY, "a/p", "fa", None), ("a", "expected", "a/e", "x", None),
            ("b", POLICY, "b/p", "fb-changed", None), ("c", POLICY, "c/p", "fc", None)]
    got = ahead.knowledge(cluster, None, jobs)
    assert submitted[1] == ["b", "c"]  # b's and c's inputs changed since
    assert got == {"a": ("a", 1), "b": ("b", 2), "c": ("c", 2)}
