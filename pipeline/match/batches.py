"""The match stage's batches: trips cut into batches of fixes and matched in order, here or on Dask.

A batch is a list of ``(vehicle_id, trip_id, t, lon, lat, sigma_m)`` (numpy arrays, fixes in
time order) of one vehicle. :class:`BatchRunner` matches them in submission order, in this
process or on a cluster; on a cluster it starts every worker's matcher *before* the stage
reads the fixes, and the stage submits each vehicle's batches as soon as they are cut and
stores each result while the workers match the next ones, so the writer's reading and
storing overlap the matching instead of framing it (the match step of a 2-worker nightly sat
on one busy core for most of its time).
"""

from __future__ import annotations

import time
from contextlib import ExitStack

import numpy as np

from pipeline.constructs.match import MatchParams, TripMatch
from pipeline.dask_pool import client_for
from pipeline.match.compact import MatchNetwork
from pipeline.match.matcher import HmmMatcher, sigma_from_fixes
from pipeline.progress import track

#: Fixes per batch sent to a worker (big enough to hide scheduling overhead).
BATCH_POINTS = 20000

#: Fixes of a vehicle its sigma is estimated from (an even sample of all of them).
SIGMA_FIXES = 2000

#: One matcher per (network, params) in each process (workers keep it between batches).
_MATCHERS: dict = {}


def _matcher(net: MatchNetwork, params: MatchParams) -> HmmMatcher:
    key = (net.fingerprint(), params)
    m = _MATCHERS.get(key)
    if m is None:
        _MATCHERS.clear()  # one network at a time: memory stays bounded
        m = _MATCHERS[key] = HmmMatcher(net, params)
    return m


def match_batch(batch: list, net: MatchNetwork, params: MatchParams) -> list[TripMatch]:
    """Match a batch of trips (runs on a worker or in-process).

    Parameters
    ----------
    batch : list of tuple
        ``(vehicle_id, trip_id, t, lon, lat, sigma_m)`` with numpy arrays, fixes in time order,
        and the vehicle's sigma (None: estimated per trip).
    net : MatchNetwork
    params : MatchParams
    """
    m = _matcher(net, params)
    return [m.match(v, tid, t, lon, lat, sigma_m=sig) for v, tid, t, lon, lat, sig in batch]


def _match_batch_cpu(batch: list, net: MatchNetwork, params: MatchParams) -> tuple[float, list[TripMatch]]:
    """:func:`match_batch` and the CPU seconds it took (this thread only: the same figure on a
    worker and in-process, whatever else the machine runs)."""
    c0 = time.thread_time()
    res = match_batch(batch, net, params)
    return time.thread_time() - c0, res


def warm_up(net: MatchNetwork, params: MatchParams) -> float:
    """Build this process's matcher and load its compiled kernels; returns the seconds taken.

    Run once per process before the batches (on every Dask worker), so that the time spent
    matching is not mixed with per-process start-up (imports, numba's cache, the grid).
    """
    t0 = time.perf_counter()
    _matcher(net, params).warm_up()
    return time.perf_counter() - t0


def vehicle_sigma(net: MatchNetwork, lon: np.ndarray, lat: np.ndarray) -> float:
    """GPS sigma of one vehicle, pooled over all its fixes (one receiver per car).

    A trip of ten fixes (30 s sampling) cannot estimate a sigma on its own; the vehicle's
    whole history can.
    """
    # Only the fixes sigma_from_fixes samples are projected (it reads ~2000 of them).
    ok = np.isfinite(lon) & np.isfinite(lat)
    lon, lat = lon[ok], lat[ok]
    step = max(1, len(lon) // SIGMA_FIXES)
    return sigma_from_fixes(net, net.to_metric(lon[::step], lat[::step]), max_fixes=SIGMA_FIXES)


def vehicle_batches(trips: list[tuple[str, str]], first: int, k: np.ndarray, t: np.ndarray, lon: np.ndarray,
                    lat: np.ndarray, sigma: float | None) -> list[list]:
    """One vehicle's trips cut into batches of about :data:`BATCH_POINTS` fixes, in trip order.

    ``trips`` are the vehicle's ``(vehicle_id, trip_id)``, numbered ``first, first + 1, ...``;
    ``k`` holds that number for each of its fixes, sorted by (``k``, time). Each trip is one run
    of rows: slicing the arrays at the run boundaries is ~10x cheaper than a pandas groupby (a
    serial step that every worker count pays). A trip without fixes gets empty arrays.
    """
    idx = np.arange(first, first + len(trips))
    lo, hi = np.searchsorted(k, idx, "left").tolist(), np.searchsorted(k, idx, "right").tolist()
    out, cur, n = [], [], 0
    for (v, tid), a, b in zip(trips, lo, hi):
        cur.append((v, tid, t[a:b], lon[a:b], lat[a:b], sigma))
        n += b - a
        if n >= BATCH_POINTS:
            out.append(cur)
            cur, n = [], 0
    if cur:
        out.append(cur)
    return out


class BatchRunner:
    """Match batches in submission order: in this process, or on a Dask cluster.

    ``with BatchRunner(net, params, workers, scheduler, any_work) as run``: :meth:`submit`
    batches (any number of times), then iterate :meth:`results`. Figures afterwards:
    ``startup_s`` (matcher build; with Dask the cluster and the part of the workers' warm-up
    that the reading did not hide), ``match_s`` (wall seconds matching: serially the batches'
    own time, on Dask from the first submission to the last result) and ``cpu_s`` (CPU
    seconds of all batches).

    Parameters
    ----------
    net, params
        The network and the matcher's parameters.
    workers, scheduler
        As for the stage; ``workers > 1`` starts a local cluster, forked from this process
        after its matcher is built.
    any_work : bool
        False: no local cluster is started (a ``scheduler`` is still connected to, so that a
        wrong address is reported on every run).
    """

    def __init__(self, net: MatchNetwork, params: MatchParams, workers: int, scheduler: str | None,
                 any_work: bool = True):
        self.net, self.params = net, params
        self.distributed = scheduler is not None or (workers > 1 and any_work)
        self.workers, self.scheduler, self.any_work = workers, scheduler, any_work
        self.startup_s = self.match_s = self.cpu_s = 0.0
        self._stack = ExitStack()
        self._queue: list = []
        self._warm = None
        self._t1 = None

    def __enter__(self) -> BatchRunner:
        t0 = time.perf_counter()
        if self.scheduler is None and self.any_work:
            warm_up(self.net, self.params)  # used right here, or inherited by the forked local workers
        if self.distributed:
            # Processes, not threads: the per-trip Python around the kernels holds the GIL. The
            # network goes to every worker once; each builds (or, forked, already has) its
            # matcher while this process reads the fixes.
            self.client = self._stack.enter_context(client_for(self.workers, self.scheduler, fork=True))
            self._net_f = self.client.scatter(self.net, broadcast=True)
            self._warm = [self.client.submit(warm_up, self._net_f, self.params, workers=[a],
                                             allow_other_workers=False, pure=False)
                          for a in self.client.scheduler_info()["workers"]]
        self.startup_s = time.perf_counter() - t0
        return self

    def __exit__(self, *exc) -> None:
        self._stack.close()

    def submit(self, batches: list[list]) -> None:
        """Queue these batches (on Dask: sent now, after every worker has warmed up)."""
        if not self.distributed:
            self._queue.extend(batches)
            return
        if self._warm is not None:  # the clock for matching starts once every worker is ready
            t0 = time.perf_counter()
            self.client.gather(self._warm)
            self._warm = None
            self._t1 = time.perf_counter()
            self.startup_s += self._t1 - t0
        self._queue.extend(self.client.submit(_match_batch_cpu, b, self._net_f, self.params, pure=False)
                           for b in batches)

    def results(self):
        """Each batch's list of :class:`TripMatch`, in submission order, as soon as it is matched."""
        for item in track(self._queue, "matching", total=len(self._queue)):
            t0 = time.perf_counter()
            cpu, res = item.result() if self.distributed else _match_batch_cpu(item, self.net, self.params)
            if not self.distributed:
                self.match_s += time.perf_counter() - t0
            self.cpu_s += cpu
            yield res
        if self.distributed and self._t1 is not None:
            self.match_s = time.perf_counter() - self._t1
