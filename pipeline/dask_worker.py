"""Set-up run in every worker process of a local Dask cluster when it starts (a Dask preload).

The nightly's single DuckDB writer is its serial path: while it writes one vehicle, the
workers parse the next ones, and on a machine with as many cores as workers the writer and
the workers take turns on the same cores. A local cluster's workers therefore run at a lower
CPU priority (:data:`WORKER_NICE`): the writer gets a core whenever it has work, and the
workers use every cycle it leaves, so the batch is never held up by its own read-ahead. The
workers of an existing cluster (``--scheduler``) are left as their owner started them.
"""

from __future__ import annotations

import os

#: The ``nice`` increment of a local worker process (0..19; the writer stays at 0).
WORKER_NICE = 10


def lower_priority(increment: int = WORKER_NICE) -> int:
    """Add ``increment`` to the nice value of every thread of this process (Linux: per thread).

    Linux applies ``nice`` to the calling thread only (threads started later inherit it), and a
    worker has started its event-loop threads before its preload runs, so each thread of
    ``/proc/self/task`` is reniced. Returns the main thread's new nice value (elsewhere
    :func:`os.nice` on the process).
    """
    tasks = "/proc/self/task"
    if not os.path.isdir(tasks):
        return os.nice(increment)
    for tid in os.listdir(tasks):
        try:
            os.setpriority(os.PRIO_PROCESS, int(tid), min(19, os.getpriority(os.PRIO_PROCESS, int(tid)) + increment))
        except (ProcessLookupError, PermissionError):  # a thread that ended meanwhile
            continue
    return os.getpriority(os.PRIO_PROCESS, os.getpid())


def dask_setup(worker) -> None:  # noqa: ARG001 - Dask's preload hook signature
    """Dask preload hook: called once in each worker process before it takes tasks."""
    lower_priority()
