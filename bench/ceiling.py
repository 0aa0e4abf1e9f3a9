"""The machine's 2-process ceiling, measured now (the fleet benchmark's yardstick, :mod:`bench.bench_fleet`).

Two processes on a shared 2-core machine do less than twice the work of one; how much less
changes minute by minute with the other users' load. A 2-worker speed-up is judged against
this ratio, measured in the same run as the nightlies.
"""

from __future__ import annotations

import os
import time

#: BLAS/OpenMP thread-count variables, all set to 1 in the ceiling's processes (see :func:`ceiling`).
SINGLE_THREAD_ENV = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "BLIS_NUM_THREADS",
                     "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS")


def _burn(n: int) -> tuple[float, float]:
    """A fixed CPU-bound task (pure Python + numpy, like the pipeline's mix): its wall and CPU seconds."""
    import numpy as np

    t0, c0 = time.perf_counter(), time.process_time()
    acc = 0
    for i in range(n):
        acc += i * i % 7
    a = np.random.default_rng(0).random((400, 400))
    for _ in range(max(1, n // 100_000)):
        a = a @ a
        a /= a.max()
    return time.perf_counter() - t0, time.process_time() - c0


def _import_numpy() -> None:
    """Pool initializer: numpy (and BLAS, with the environment it was spawned with) loaded before timing."""
    import numpy  # noqa: F401


def _threads() -> int | None:
    """OS threads of this process (Linux ``/proc``; None elsewhere): OpenBLAS starts its own at import."""
    try:
        with open("/proc/self/status") as f:
            return next(int(ln.split()[1]) for ln in f if ln.startswith("Threads:"))
    except (OSError, StopIteration):
        return None


def ceiling(n: int = 12_000_000, repeats: int = 3) -> dict:
    """The machine's 2-process ceiling now: 2 x (time of the task alone) / (wall of two at once).

    Each process must use one core, as a Dask worker of the nightly does (one thread per
    worker). numpy's ``a @ a`` goes to OpenBLAS, which by default runs one thread per core,
    so "the task alone" already used both cores and the ceiling came out x1.08 on a quiet
    2-core machine: the figure compared the nightly's 2 workers with a task that was itself
    parallel. The pool's processes are therefore *spawned* (not forked from this process,
    whose numpy is loaded with its threads) with every BLAS/OpenMP thread variable
    (:data:`SINGLE_THREAD_ENV`) at 1 in their environment, which BLAS reads when numpy is
    first imported there. An initializer would be too late for a forked child or one that
    imported numpy while unpickling its task. ``threads_per_process`` shows it (OS threads of a
    pool process with numpy loaded: 1, where OpenBLAS's own start a second one on 2 cores), and
    ``cpu_per_wall`` of the task alone (~1.0 on an idle core; below 1 when the machine is busy,
    above 1 when BLAS threads). Each figure is the best of ``repeats`` (other processes on a
    shared machine can only make a run slower).
    """
    import multiprocessing

    saved = {k: os.environ.get(k) for k in SINGLE_THREAD_ENV}
    os.environ.update({k: "1" for k in SINGLE_THREAD_ENV})  # inherited by the processes spawned below
    alone, pair = [], []
    try:
        # A Pool starts both processes at once (an executor spawns them on demand, maybe mid-measure).
        with multiprocessing.get_context("spawn").Pool(2, initializer=_import_numpy) as pool:
            pool.map(_burn, [10_000, 10_000], chunksize=1)
            threads = pool.apply(_threads)  # with numpy loaded: 1 when BLAS runs on the caller's thread
            for _ in range(repeats):  # the best of each: other load on a shared machine only slows
                alone.append(pool.apply(_burn, (n,)))
                t0 = time.perf_counter()
                pool.map(_burn, [n, n], chunksize=1)
                pair.append(time.perf_counter() - t0)
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    one, one_cpu = min(alone)
    two = min(pair)
    return {"one_s": round(one, 2), "two_wall_s": round(two, 2), "speedup": round(2 * one / two, 3),
            "cpu_per_wall": round(one_cpu / one, 2), "threads_per_process": threads}
