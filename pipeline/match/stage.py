"""The match stage: unmatched trips -> ``matched_segments`` + ``match_quality``.

Parallelism (Dask): trips are independent, so they are cut into batches (by trip, in a fixed
order) and mapped over a Dask cluster — a ``LocalCluster`` of worker *processes* for
``workers > 1`` or an existing scheduler for ``scheduler=ADDR``. Workers never open the DuckDB
file: the stage reads the network once, ships the picklable :class:`MatchNetwork` to every
worker (``scatter(broadcast=True)``), and each worker builds one matcher per network and
reuses it. Results come back in submission order and this process, the single writer,
stores them, so the tables are identical whatever the number of workers.

Start-up is kept small and timed apart (``startup_s``): local workers are forked from this
process after it has built its matcher, and each worker warms up before the batches are
sent; batches are ~20 k fixes, so the per-task cost of Dask (~1 ms) is far below the work.
"""

from __future__ import annotations

import time
from collections import Counter

import numpy as np
import pandas as pd

from pipeline.constructs.match import MatchParams, TripMatch
from pipeline.dask_pool import check_workers, client_for
from pipeline.db import insert_frame, registered, stage_run
from pipeline.errors import KerbError
from pipeline.match.compact import MatchNetwork
from pipeline.match.matcher import HmmMatcher, sigma_from_fixes
from pipeline.progress import step, track

#: Fixes per batch sent to a worker (big enough to hide scheduling overhead).
BATCH_POINTS = 20000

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


def vehicle_sigmas(net: MatchNetwork, fixes: pd.DataFrame) -> dict[str, float]:
    """GPS sigma per vehicle, pooled over all its fixes (one receiver per car).

    A trip of ten fixes (30 s sampling) cannot estimate a sigma on its own; the vehicle's
    whole history can.
    """
    out = {}
    for v, g in fixes.groupby("vehicle_id", sort=True):
        out[v] = sigma_from_fixes(net, net.to_metric(g["lon"].to_numpy(), g["lat"].to_numpy()))
    return out


def _batches(fixes: pd.DataFrame, trips: list[tuple[str, str]], sigmas: dict) -> list[list]:
    """Trips in ``trips`` order, cut into batches of about :data:`BATCH_POINTS` fixes.

    ``fixes`` is sorted by (vehicle, trip, time), so each trip is one run of rows: slicing
    three arrays at the run boundaries is ~10x cheaper than a pandas groupby (a serial step
    that every worker count pays).
    """
    v = fixes["vehicle_id"].to_numpy(dtype=object)
    tr = fixes["trip_id"].to_numpy(dtype=object)
    t, lon, lat = (fixes[c].to_numpy(np.float64) for c in ("t", "lon", "lat"))
    cut = np.flatnonzero((v[1:] != v[:-1]) | (tr[1:] != tr[:-1])) + 1
    lo = np.r_[0, cut] if len(v) else np.zeros(0, np.int64)
    hi = np.r_[cut, len(v)] if len(v) else np.zeros(0, np.int64)
    runs = {(v[a], tr[a]): (a, b) for a, b in zip(lo.tolist(), hi.tolist())}
    out, cur, n = [], [], 0
    empty = np.zeros(0)
    for key in trips:
        r = runs.get(key)
        arrs = (empty, empty, empty) if r is None else (t[r[0]:r[1]], lon[r[0]:r[1]], lat[r[0]:r[1]])
        cur.append((key[0], key[1], *arrs, sigmas.get(key[0])))
        n += len(arrs[0])
        if n >= BATCH_POINTS:
            out.append(cur)
            cur, n = [], 0
    if cur:
        out.append(cur)
    return out


def _run_batches(batches, net, params, workers: int, scheduler: str | None):
    """Results in batch order, and the wall seconds spent matching, the start-up seconds and
    the CPU seconds of all batches together.

    Start-up (cluster, worker imports, one matcher per worker) is timed apart from matching:
    with the compiled matcher a worker's start-up costs as much as matching ~10^5 fixes.
    """
    if not batches and scheduler is None:
        return [], 0.0, 0.0, 0.0
    t0 = time.perf_counter()
    if scheduler is None:
        warm_up(net, params)  # used right here, or inherited by the forked local workers
    if scheduler is None and workers <= 1:
        t1 = time.perf_counter()
        res, cpu = [], 0.0
        for b in track(batches, "matching", total=len(batches)):
            c, r = _match_batch_cpu(b, net, params)
            res.extend(r)
            cpu += c
        return res, time.perf_counter() - t1, t1 - t0, cpu
    # Processes, not threads: the per-trip Python around the kernels holds the GIL. Forked
    # workers start with this process's matcher (built above) and kernels loaded.
    with client_for(workers, scheduler, fork=True) as client:
        # The network goes to every worker once; each builds (or, forked, already has)
        # its matcher before the clock for matching starts.
        net_f = client.scatter(net, broadcast=True)
        addrs = list(client.scheduler_info()["workers"])
        client.gather([client.submit(warm_up, net_f, params, workers=[a], allow_other_workers=False,
                                     pure=False) for a in addrs])
        t1 = time.perf_counter()
        futs = [client.submit(_match_batch_cpu, b, net_f, params, pure=False) for b in batches]
        res, cpu = [], 0.0
        for f in track(futs, "matching", total=len(futs)):
            c, r = f.result()
            res.extend(r)
            cpu += c
        return res, time.perf_counter() - t1, t1 - t0, cpu


def _frames(results: list[TripMatch], net: MatchNetwork, run_id: int):
    seg_rows, q_rows = [], []
    for r in results:
        for seq, sidx, te, tx, piece, fr, cnt in r.rows:
            seg_rows.append((r.vehicle_id, r.trip_id, seq, net.segment_ids[sidx], te, tx, piece, fr, cnt))
        q_rows.append((r.vehicle_id, r.trip_id, r.status, r.n_fixes, r.n_matched, r.n_pieces, len(r.rows),
                       r.score, r.mean_dist_m, r.sigma_m, r.beta_m, r.message, run_id))
    seg = pd.DataFrame(seg_rows, columns=["vehicle_id", "trip_id", "seq", "segment_id", "t_enter",
                                          "t_exit", "piece", "fraction", "n_fixes"])
    q = pd.DataFrame(q_rows, columns=["vehicle_id", "trip_id", "status", "n_fixes", "n_matched", "n_pieces",
                                      "n_segments", "score", "mean_dist_m", "sigma_m", "beta_m", "message",
                                      "run_id"])
    return seg, q


def match_trips(con, vehicle: str | None = None, workers: int = 1, scheduler: str | None = None,
                params: MatchParams | None = None) -> dict:
    """Map-match every unmatched trip (of one vehicle, or all).

    Parameters
    ----------
    con : duckdb.DuckDBPyConnection
        Read-write connection.
    vehicle : str, optional
        Only this vehicle's trips.
    workers : int
        > 1: a Dask LocalCluster with this many worker processes.
    scheduler : str, optional
        Address of an existing Dask scheduler (overrides ``workers``).
    params : MatchParams, optional

    Returns
    -------
    dict
        ``trips``, ``status`` counts, ``segments`` written, ``points``, ``wall_s`` (whole stage),
        ``startup_s`` (matcher build, and for Dask the cluster and its workers), ``match_s``
        (wall seconds matching), ``match_cpu_s`` (CPU seconds of all batches), ``points_per_s``.

    Raises
    ------
    KerbError
        No network, bad ``workers``, unreachable scheduler, unknown vehicle.
    """
    check_workers(workers)
    params = params or MatchParams()
    net = MatchNetwork.from_db(con)
    where, args = "NOT coalesce(matched, FALSE)", []
    if vehicle is not None:
        if not con.execute("SELECT count(*) FROM trips WHERE vehicle_id = ?", [vehicle]).fetchone()[0]:
            raise KerbError(f"--vehicle {vehicle}: no trips for this vehicle (ingest its GPS first)")
        where += " AND vehicle_id = ?"
        args.append(vehicle)
    trips = [tuple(r) for r in con.execute(
        f"SELECT vehicle_id, trip_id FROM trips WHERE {where} ORDER BY vehicle_id, trip_id", args).fetchall()]
    t0 = time.perf_counter()
    run_params = {"vehicle": vehicle, "workers": workers, "scheduler": scheduler, **params.as_dict()}
    with stage_run(con, "match", run_params) as rec:
        fixes = con.execute(
            f"""SELECT g.vehicle_id, g.trip_id, epoch(g.t) AS t, g.lon, g.lat
                FROM gps_points g JOIN (SELECT vehicle_id, trip_id FROM trips WHERE {where}) u
                  ON g.vehicle_id = u.vehicle_id AND g.trip_id = u.trip_id
                ORDER BY g.vehicle_id, g.trip_id, g.t""", args).df()
        step(f"matching {len(trips)} trip(s), {len(fixes)} fixes on {net.n} segments")
        sigmas = vehicle_sigmas(net, fixes) if params.sigma_m is None and len(fixes) else {}
        batches = _batches(fixes, trips, sigmas)
        # Also with nothing to match: a wrong --scheduler is reported every time, not only
        # on nights with new trips.
        results, match_s, startup_s, cpu_s = _run_batches(batches, net, params, workers, scheduler)
        seg, q = _frames(results, net, rec.run_id)
        con.execute("DELETE FROM match_quality WHERE (vehicle_id, trip_id) NOT IN "
                    "(SELECT vehicle_id, trip_id FROM trips)")
        if trips:
            with registered(con, "_kerb_match_todo", pd.DataFrame(trips, columns=["vehicle_id", "trip_id"])):
                for table in ("matched_segments", "match_quality"):
                    con.execute(f"DELETE FROM {table} WHERE (vehicle_id, trip_id) IN "
                                "(SELECT vehicle_id, trip_id FROM _kerb_match_todo)")
                insert_frame(con, "matched_segments", seg,
                             ["vehicle_id", "trip_id", "seq", "segment_id", "t_enter", "t_exit", "piece", "fraction",
                              "n_fixes"],
                             "vehicle_id, trip_id, seq, segment_id, to_timestamp(t_enter), to_timestamp(t_exit), "
                             "piece, fraction, n_fixes")
                insert_frame(con, "match_quality", q)
                con.execute("UPDATE trips SET matched = TRUE WHERE (vehicle_id, trip_id) IN "
                            "(SELECT vehicle_id, trip_id FROM _kerb_match_todo)")
        wall = time.perf_counter() - t0
        status = dict(sorted(Counter(r.status for r in results).items()))
        rec.rows_in = len(fixes)
        rec.rows_out = len(seg)
        rec.message = ", ".join(f"{k}={v}" for k, v in status.items()) or "nothing to match"
    return {
        "trips": len(trips),
        "matched": int(sum(r.status in ("ok", "split") for r in results)),
        "status": status,
        "segments": int(len(seg)),
        "points": int(len(fixes)),
        "workers": workers if scheduler is None else None,
        "scheduler": scheduler,
        "wall_s": round(wall, 3),
        "startup_s": round(startup_s, 3),
        "match_s": round(match_s, 3),
        "match_cpu_s": round(cpu_s, 3),
        "points_per_s": round(len(fixes) / wall, 1) if wall > 0 else None,
    }
