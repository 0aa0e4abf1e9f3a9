"""The match stage: unmatched trips -> ``matched_segments`` + ``match_quality``.

Parallelism (Dask): trips are independent, so they are cut into batches (by trip, in a fixed
order) and mapped over a Dask cluster — a ``LocalCluster`` of worker *processes* for
``workers > 1`` or an existing scheduler for ``scheduler=ADDR``. Workers never open the DuckDB
file: the stage reads the network once, ships the picklable :class:`MatchNetwork` to every
worker (``scatter(broadcast=True)``), and each worker builds one matcher per network and
reuses it. Results come back in submission order and this process, the single writer,
stores them, so the tables are identical whatever the number of workers.

Start-up is kept small and timed apart (``startup_s``): local workers are forked from this
process after it has built its matcher, and each worker warms up while this process reads the
fixes; batches are ~20 k fixes, so the per-task cost of Dask (~1 ms) is far below the work.
Each vehicle's batches are sent as soon as they are cut, and each result is stored as it
comes back (:mod:`pipeline.match.batches`).
"""

from __future__ import annotations

import time
from collections import Counter

import numpy as np
import pandas as pd

from pipeline.constructs.match import MatchParams, TripMatch
from pipeline.dask_pool import beside_workers, check_workers
from pipeline.db import insert_frame, registered, stage_run
from pipeline.errors import KerbError
from pipeline.match.batches import BatchRunner, vehicle_batches, vehicle_sigma
from pipeline.match.compact import MatchNetwork
from pipeline.progress import step

#: Matched segment rows stored at once while the workers match the next batches.
STORE_ROWS = 50000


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


def _store(con, results: list[TripMatch], net: MatchNetwork, run_id: int, status: Counter) -> int:
    """Insert these trips' rows (``matched_segments``, ``match_quality``); returns the segment rows."""
    if not results:
        return 0
    seg, q = _frames(results, net, run_id)
    if len(seg):
        insert_frame(con, "matched_segments", seg,
                     ["vehicle_id", "trip_id", "seq", "segment_id", "t_enter", "t_exit", "piece", "fraction",
                      "n_fixes"],
                     "vehicle_id, trip_id, seq, segment_id, to_timestamp(t_enter), to_timestamp(t_exit), piece, "
                     "fraction, n_fixes")
    insert_frame(con, "match_quality", q)
    status.update(r.status for r in results)
    return len(seg)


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
    status, n_points, n_segments = Counter(), 0, 0
    # Also with nothing to match the runner connects: a wrong --scheduler is reported every
    # time, not only on nights with new trips.
    with stage_run(con, "match", run_params) as rec, beside_workers(con, workers if trips else 1, scheduler), \
            BatchRunner(net, params, workers, scheduler, any_work=bool(trips)) as run:
        con.execute("DELETE FROM match_quality WHERE (vehicle_id, trip_id) NOT IN "
                    "(SELECT vehicle_id, trip_id FROM trips)")
        if trips:
            todo = pd.DataFrame(trips, columns=["vehicle_id", "trip_id"]).assign(k=np.arange(len(trips)))
            with registered(con, "_kerb_match_todo", todo):
                # Numbers, not strings: each fix carries its trip's index k in ``trips``.
                fx = con.execute(
                    """SELECT u.k, epoch(g.t) AS t, g.lon, g.lat
                       FROM gps_points g JOIN _kerb_match_todo u
                         ON g.vehicle_id = u.vehicle_id AND g.trip_id = u.trip_id
                       ORDER BY u.k, g.t""").fetchnumpy()
                k, t, lon, lat = (np.asarray(fx[c], dtype) for c, dtype in
                                  (("k", np.int64), ("t", np.float64), ("lon", np.float64), ("lat", np.float64)))
                n_points = len(k)
                step(f"matching {len(trips)} trip(s), {n_points} fixes on {net.n} segments")
                # Vehicle by vehicle (trips are sorted by vehicle): the workers start on the
                # first vehicle's batches while this process estimates the next one's sigma.
                cuts = [0] + [i for i in range(1, len(trips)) if trips[i][0] != trips[i - 1][0]] + [len(trips)]
                for ka, kb in zip(cuts[:-1], cuts[1:]):
                    ra, rb = np.searchsorted(k, [ka, kb]).tolist()
                    sigma = vehicle_sigma(net, lon[ra:rb], lat[ra:rb]) if params.sigma_m is None and rb > ra else None
                    run.submit(vehicle_batches(trips[ka:kb], ka, k[ra:rb], t[ra:rb], lon[ra:rb], lat[ra:rb], sigma))
                # The old rows go while the workers match; each batch is stored as it comes back.
                for table in ("matched_segments", "match_quality"):
                    con.execute(f"DELETE FROM {table} WHERE (vehicle_id, trip_id) IN "
                                "(SELECT vehicle_id, trip_id FROM _kerb_match_todo)")
                done: list[TripMatch] = []
                rows = 0
                for results in run.results():
                    done += results
                    rows += sum(len(r.rows) for r in results)
                    if rows >= STORE_ROWS:  # an insert costs ~25 ms besides its rows
                        n_segments += _store(con, done, net, rec.run_id, status)
                        done, rows = [], 0
                n_segments += _store(con, done, net, rec.run_id, status)
                con.execute("UPDATE trips SET matched = TRUE WHERE (vehicle_id, trip_id) IN "
                            "(SELECT vehicle_id, trip_id FROM _kerb_match_todo)")
        wall = time.perf_counter() - t0
        status = dict(sorted(status.items()))
        rec.rows_in = n_points
        rec.rows_out = n_segments
        rec.message = ", ".join(f"{k}={v}" for k, v in status.items()) or "nothing to match"
    return {
        "trips": len(trips),
        "matched": int(status.get("ok", 0) + status.get("split", 0)),
        "status": status,
        "segments": int(n_segments),
        "points": int(n_points),
        "workers": workers if scheduler is None else None,
        "scheduler": scheduler,
        "wall_s": round(wall, 3),
        "startup_s": round(run.startup_s, 3),
        "match_s": round(run.match_s, 3),
        "match_cpu_s": round(run.cpu_s, 3),
        "points_per_s": round(n_points / wall, 1) if wall > 0 else None,
    }
