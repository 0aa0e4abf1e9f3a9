"""Dask plumbing shared by the stages that distribute (mine, plan; the nightly's shared cluster).

Pattern (the one :mod:`pipeline.match.stage` introduced): this process is the single DuckDB
writer. It reads each task's inputs, maps a pure function over them on a Dask cluster (worker
*processes*; workers never open the database file), collects the results in submission order
and writes them itself, so the tables do not depend on the number of workers.

- ``workers == 1`` and no scheduler: no Dask at all, the function runs in this process.
- ``workers > 1``: a ``LocalCluster`` of that many single-threaded worker processes.
- ``scheduler="tcp://host:8786"``: an existing cluster (``workers`` is then ignored).

:class:`SharedCluster` lets a batch (the nightly) start one local cluster lazily and hand its
address to every stage as ``scheduler``, instead of each stage starting its own.
"""

from __future__ import annotations

import os
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager

import duckdb
import numpy as np

from pipeline.db import ensure_schema, insert_frame
from pipeline.errors import KerbError
from pipeline.progress import track


def check_workers(workers: int) -> None:
    """KerbError for a worker count below 1."""
    if workers < 1:
        raise KerbError(f"--workers {workers}: must be at least 1")


def local_cluster(workers: int, fork: bool = False):
    """A LocalCluster of ``workers`` single-threaded worker processes, quiet and without dashboard.

    Parameters
    ----------
    workers : int
    fork : bool
        Fork the workers from this process (Linux) instead of spawning them: a forked worker
        starts with this process's imports and warm objects (the matcher's compiled kernels),
        a spawned one re-imports numpy, pandas and numba first (~2 s a worker on a busy
        machine). Workers must never touch this process's DuckDB connection.
    """
    # dask: start-up time; only runs with workers need it
    import dask
    from dask.distributed import LocalCluster

    method = "fork" if fork and sys.platform == "linux" else "spawn"
    # A Nanny writes its pre-spawn environment into its own process's os.environ, so a plain
    # LocalCluster started earlier in this process left Dask's value there for every later
    # child to inherit; the parent's malloc read its settings at start and is not affected.
    if os.environ.get("MALLOC_TRIM_THRESHOLD_") == str(dask.config.get(
            "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_", None)):
        del os.environ["MALLOC_TRIM_THRESHOLD_"]
    # No statistical profiler in the workers: it samples every thread every 10 ms. The system
    # monitor (psutil every 500 ms, host-wide disk counters) runs in the scheduler, i.e. in the
    # writer's process: it cost the single writer ~2 % of a fleet nightly, for a dashboard we do not open.
    # Dask starts workers with MALLOC_TRIM_THRESHOLD_=65536 (to return freed memory to the OS
    # at once), which also turns off glibc's adaptive mmap threshold: every large array is then
    # a fresh mmap, and decoding a vehicle's CAN logs took 4.1 s instead of 2.6 s (5x the page
    # faults); our workers live for one batch, so glibc keeps its defaults. Tasks go to the
    # workers as soon as they are submitted (worker-saturation inf), not one at a time as each
    # finishes, since the scheduler shares the busy writer's process (the 2-worker fleet nightly:
    # 227 -> 214 s). The preload lowers the workers' CPU priority below the writer's
    # (:mod:`pipeline.dask_worker`). The event-loop tick (every 20 ms in every process, to log
    # a blocked loop), work stealing and the memory monitors (100 ms) run once a second: an
    # idle 2-worker cluster cost the writer's process 0.89 and each worker 0.37 CPU seconds in
    # 20 s; 0.18 and 0.07 with these.
    with dask.config.set({"distributed.worker.multiprocessing-method": method,
                          "distributed.worker.profile.enabled": False,
                          "distributed.admin.system-monitor.interval": "10s",
                          "distributed.admin.system-monitor.disk": False,
                          "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None,
                          "distributed.worker.preload": ["pipeline.dask_worker"],
                          "distributed.scheduler.worker-saturation": float("inf"),
                          "distributed.admin.tick.interval": "1s",
                          "distributed.scheduler.work-stealing-interval": "1s",
                          "distributed.worker.memory.monitor-interval": "1s"}):
        return LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                            silence_logs=40)


@contextmanager
def client_for(workers: int, scheduler: str | None, fork: bool = False):
    """A Dask client (None: run serially in this process).

    ``fork``: a local cluster's workers are forked (see :func:`local_cluster`).

    Raises
    ------
    KerbError
        ``workers < 1`` or a scheduler that cannot be reached.
    """
    check_workers(workers)
    if scheduler is None and workers <= 1:
        yield None
        return
    # dask: start-up time; only runs with workers need it
    from dask.distributed import Client

    cluster = None
    try:
        if scheduler is not None:
            try:
                client = Client(scheduler, timeout="5s")
            except (OSError, ValueError, TypeError) as e:
                raise KerbError(f"--scheduler {scheduler}: cannot connect to a Dask scheduler ({e})") from None
        else:
            cluster = local_cluster(workers, fork=fork)
            client = Client(cluster)
        with client:
            yield client
    finally:
        if cluster is not None:
            cluster.close()


def writer_threads(workers: int, scheduler: str | None) -> int | None:
    """DuckDB threads for this (the writer's) process while a local cluster of ``workers`` runs.

    The cores the workers leave, at least one. None: DuckDB's default (a thread per core)
    stays, because nothing else runs here (serial) or the workers are another machine's
    (``scheduler``). Beside 2 local workers on 2 cores the default made the writer's queries
    run on two threads that took the workers' cores: a 2-worker fleet nightly spent ~30 s more
    CPU and took 10–17 % longer (see the README's scale-out section).
    """
    if scheduler is not None or workers <= 1:
        return None
    return max(1, len(os.sched_getaffinity(0)) - workers)


@contextmanager
def beside_workers(con: duckdb.DuckDBPyConnection, workers: int, scheduler: str | None) -> Iterator[None]:
    """For the block, ``con`` uses :func:`writer_threads` threads (its setting is restored after)."""
    n = writer_threads(workers, scheduler)
    if n is None:
        yield
        return
    before = con.execute("SELECT current_setting('threads')").fetchone()[0]
    con.execute(f"SET threads = {n}")
    try:
        yield
    finally:
        con.execute(f"SET threads = {int(before)}")


def map_ordered(client, fn: Callable, items: Iterable, *args, desc: str = "tasks", broadcast: tuple = (),
                total: int | None = None, priority: int = 0) -> tuple[list, float]:
    """``[fn(item, *broadcast, *args) for item in items]`` on the cluster, in order.

    Parameters
    ----------
    client : dask.distributed.Client or None
        None: serial, in this process.
    fn : callable
        A picklable, pure function (module level).
    items : iterable
        One task each.
    *args
        Small extra arguments passed with every task.
    desc : str
        Progress label.
    broadcast : tuple
        Big shared arguments: scattered once to every worker, passed before ``args``.
    total : int, optional
        Number of items (for the progress bar when ``items`` has no length).
    priority : int
        Dask priority of the tasks: above 0 they run before tasks queued earlier on the same
        cluster (the nightly's policy tasks, submitted ahead while the writer plans).

    Returns
    -------
    (list, float)
        The results in item order, and the seconds spent computing them.
    """
    t0 = time.perf_counter()
    out = list(iter_ordered(client, fn, items, *args, desc=desc, broadcast=broadcast, total=total,
                            priority=priority))
    return out, time.perf_counter() - t0


def iter_ordered(client, fn: Callable, items: Iterable, *args, desc: str = "tasks", broadcast: tuple = (),
                 total: int | None = None, priority: int = 0) -> Iterator:
    """:func:`map_ordered`'s results one by one, in item order, each as soon as it is done.

    All tasks are submitted first, so the caller can store a result while the workers compute
    the next ones (serially, each item is computed when the caller asks for it).
    """
    if client is None:
        yield from (fn(it, *broadcast, *args) for it in track(items, desc, total=total))
        return
    shared = [client.scatter(b, broadcast=True) for b in broadcast]
    futs = [client.submit(fn, it, *shared, *args, pure=False, priority=priority) for it in items]
    yield from (f.result() for f in track(futs, desc, total=len(futs)))


def results_with_ahead(todo: list[tuple], ahead: dict | None, fn: Callable, *args, workers: int = 1,
                       scheduler: str | None = None, desc: str = "tasks") -> list:
    """``fn(item, *args)`` for every ``(item, key)`` of ``todo``, in order, using ``ahead[key]``
    (a result, or a Dask future of it submitted earlier by the caller) where there is one.

    The items without one are mapped now (:func:`map_ordered` on ``workers``/``scheduler``).
    """
    ahead = ahead or {}
    rest = [(it, k) for it, k in todo if k not in ahead]
    got: dict = {}
    if rest:
        with client_for(workers, scheduler) as client:
            res, _ = map_ordered(client, fn, [it for it, _ in rest], *args, desc=desc)
        got = dict(zip((k for _, k in rest), res))
    out = []
    for _, k in todo:
        r = got[k] if k in got else ahead[k]
        out.append(r.result() if hasattr(r, "result") else r)
    return out


class _Background:
    """``fn()`` in a daemon thread; :meth:`result` waits and re-raises its error in the caller's thread."""

    def __init__(self, fn: Callable, name: str):
        self._box: dict = {}

        def run():
            try:
                self._box["value"] = fn()
            except BaseException as e:  # re-raised by result()
                self._box["error"] = e

        self.thread = threading.Thread(target=run, name=name, daemon=True)
        self.thread.start()

    def result(self):
        self.thread.join()
        if "error" in self._box:
            raise self._box["error"]
        return self._box.get("value")


class SharedCluster:
    """One Dask cluster for a whole batch, started on first use.

    Parameters
    ----------
    workers : int
        > 1: a local cluster of this many processes when first needed.
    scheduler : str, optional
        An existing scheduler: used as it is, nothing is started.
    """

    def __init__(self, workers: int, scheduler: str | None):
        check_workers(workers)
        self.workers, self.scheduler = workers, scheduler
        self._cluster = None
        self._client = None
        self._starting = None
        self._closing = None

    @property
    def serial(self) -> bool:
        """True when the batch runs in process (one worker, no scheduler): nothing to submit."""
        return self.scheduler is None and self.workers <= 1

    def start(self) -> None:
        """Start a local cluster now, in the background (its worker processes take seconds to
        import numpy, pandas and the pipeline; the batch hashes its inbox meanwhile)."""
        if (self.scheduler is not None or self.workers <= 1 or self._cluster is not None
                or self._starting is not None):
            return
        self._starting = _Background(lambda: local_cluster(self.workers), "kerb-cluster-start")

    def address(self) -> str | None:
        """Scheduler address for the stages (None: serial)."""
        if self.scheduler is not None:
            return self.scheduler
        if self.workers <= 1:
            return None
        if self._starting is not None:
            starting, self._starting = self._starting, None
            self._cluster = starting.result()
        if self._cluster is None:
            self._cluster = local_cluster(self.workers)
        return self._cluster.scheduler_address

    def client(self):
        """A client of the shared cluster for submitting work ahead (None: serial)."""
        addr = self.address()
        if addr is None:
            return None
        if self._client is None:
            # dask: start-up time; only runs with workers need it
            from dask.distributed import Client

            try:
                # A local cluster's scheduler runs in this (the writer's) process: results fetched
                # straight from the workers are not also relayed through it.
                self._client = Client(addr, timeout="5s", direct_to_workers=self.scheduler is None)
            except (OSError, ValueError, TypeError) as e:
                raise KerbError(f"--scheduler {addr}: cannot connect to a Dask scheduler ({e})") from None
        return self._client

    def close_in_background(self) -> None:
        """Start stopping the cluster in a thread, while the batch does its last writes (a local
        cluster's workers take ~0.5 s to exit, and nothing is left to submit); :meth:`close` waits."""
        if self._closing is None and not self.serial:
            self._closing = _Background(self._close_now, "kerb-cluster-close")

    def close(self) -> None:
        """Stop the local cluster if one was started (or wait for :meth:`close_in_background`)."""
        if self._closing is not None:
            closing, self._closing = self._closing, None
            closing.result()
        self._close_now()

    def _close_now(self) -> None:
        if self._starting is not None:
            try:
                self.address()
            except Exception:  # a cluster that failed to start has nothing to stop
                pass
        if self._client is not None:
            self._client.close()
            self._client = None
        if self._cluster is not None:
            self._cluster.close()
            self._cluster = None


def to_wire(table) -> bytes:
    """An Arrow table as IPC stream bytes (for shipping to / from workers)."""
    # pyarrow: start-up time; only its file formats need it
    import pyarrow as pa

    sink = pa.BufferOutputStream()
    with pa.ipc.new_stream(sink, table.schema) as w:
        w.write_table(table)
    return sink.getvalue().to_pybytes()


def from_wire(data: bytes):
    """The Arrow table of :func:`to_wire`, in freshly allocated (64-byte aligned) memory.

    Buffers that arrive through Dask's serialisation can sit at odd offsets; Arrow's scan
    (used by DuckDB to read a registered table) then warns about every one.
    """
    # pyarrow: start-up time; only its file formats need it
    import pyarrow as pa

    buf = pa.allocate_buffer(len(data))
    np.frombuffer(buf, dtype=np.uint8)[:] = np.frombuffer(data, dtype=np.uint8)
    return pa.ipc.open_stream(buf).read_all()


def private_db(tables: dict):
    """An in-memory DuckDB with the pipeline's schema and these rows (``{table: to_wire bytes}``).

    How a worker runs a stage's own per-vehicle code without opening the database file: the
    writer ships the rows the code reads, the worker answers from its private copy.

    One DuckDB thread: a worker is one single-threaded process per core, and DuckDB's default
    (a thread per core) made each of 2 workers run 2 threads on a 2-core machine, so the
    workers' queries and their Python fought for the same cores as the writer's.
    """
    con = duckdb.connect(":memory:", config={"threads": 1})
    ensure_schema(con)
    for name, rows in tables.items():
        insert_frame(con, name, from_wire(rows), by_name=True)
    return con

