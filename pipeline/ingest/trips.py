"""Split each vehicle's GPS stream into trips.

A new trip starts where the time between two fixes exceeds ``gap_s`` (default 5 min), where
the ignition went off in between (``can_signals.ignition_on`` turning false; engine off is
*not* a trip end for a hybrid, it is EV mode), or where the file's own trip number changes
(VED). ``trip_id`` = ``{vehicle}-{t_start:%Y%m%dT%H%M%S}`` (UTC), so the same points give
the same ids on every run. Trips are recomputed for the whole stream of every vehicle a file
touched, inside that file's transaction, over the file's time window widened to every trip
within ``gap_s`` of it (trips further away cannot change: new fixes only join or split trips
they come near, and ignition events only add boundaries), so a nightly file costs its own
size, not the vehicle's history. A trip whose points are unchanged (same id, ends and count)
keeps its ``matched`` flag, any other is unmatched, and map-matching rows of trips that are no
longer matched are removed.
"""

from __future__ import annotations

import duckdb
import pandas as pd

#: "Whole stream" window (epoch microseconds, 1900..2200).
_T_ALL = (-2_208_988_800_000_000, 7_258_118_400_000_000)

#: Default trip-splitting parameters.
GAP_S = 300.0
MIN_POINTS = 10
MIN_DURATION_S = 60.0


def resplit_trips(con, vehicles, gap_s: float = GAP_S, min_points: int = MIN_POINTS,
                  min_duration_s: float = MIN_DURATION_S, windows: dict | None = None) -> dict:
    """Recompute ``trips`` and ``gps_points.trip_id`` / ``can_signals.trip_id`` for vehicles.

    Parameters
    ----------
    con : duckdb.DuckDBPyConnection
        Inside the caller's transaction.
    vehicles : iterable of str
    gap_s : float
        Time gap that ends a trip.
    min_points, min_duration_s
        Trips with fewer fixes or shorter than this are kept but flagged ``short``.
    windows : dict, optional
        vehicle -> (first, last) time (epoch microseconds) of the data just added; a vehicle
        without a window is re-split over its whole stream.

    Returns
    -------
    dict
        ``trips`` (count for these vehicles), ``short_trips``, ``trips_unmatched``.
    """
    vehicles = sorted({v for v in vehicles if v is not None})
    if not vehicles:
        return {"trips": 0, "short_trips": 0, "trips_unmatched": 0}
    windows = windows or {}
    # The vehicles as constants too: a constant filter lets DuckDB skip the row groups of other
    # vehicles (zone maps), where a join with _kerb_veh scans the whole fleet's rows; a fleet's
    # vehicles all cover the same days, so the time bounds alone skip nothing.
    in_veh = "(" + ", ".join("?" * len(vehicles)) + ")"
    lo = [windows.get(v, (_T_ALL[0], _T_ALL[1]))[0] for v in vehicles]
    hi = [windows.get(v, (_T_ALL[0], _T_ALL[1]))[1] for v in vehicles]
    con.register("_kerb_veh", pd.DataFrame({
        "vehicle_id": vehicles,
        "lo": pd.to_datetime(pd.Series(lo, dtype="int64"), unit="us", utc=True),
        "hi": pd.to_datetime(pd.Series(hi, dtype="int64"), unit="us", utc=True)}))
    try:
        # Widen each window to the trips within gap_s of it: only those can change.
        con.execute(
            """
            CREATE OR REPLACE TEMP TABLE _kerb_win AS
            SELECT w.vehicle_id, least(w.lo, coalesce(min(t.t_start), w.lo)) AS lo,
                   greatest(w.hi, coalesce(max(t.t_end), w.hi)) AS hi
            FROM _kerb_veh w LEFT JOIN trips t ON t.vehicle_id = w.vehicle_id
                 AND epoch(t.t_end) >= epoch(w.lo) - ? AND epoch(t.t_start) <= epoch(w.hi) + ?
            GROUP BY w.vehicle_id, w.lo, w.hi
            """, [gap_s, gap_s])
        con.execute(_SPLIT_SQL.format(in_veh=in_veh), [*vehicles, *vehicles, gap_s])
        con.execute(
            """
            CREATE OR REPLACE TEMP TABLE _kerb_new_trips AS
            WITH g AS (
                SELECT vehicle_id, seq, min(t) AS t_start, max(t) AS t_end, count(*) AS n_points,
                       any_value(reason ORDER BY t) AS split_reason
                FROM _kerb_pts GROUP BY vehicle_id, seq
            ), named AS (
                SELECT *, vehicle_id || '-' || strftime(timezone('UTC', t_start), '%Y%m%dT%H%M%S') AS base
                FROM g
            )
            SELECT vehicle_id, seq, t_start, t_end, n_points, split_reason,
                   CASE WHEN row_number() OVER (PARTITION BY vehicle_id, base ORDER BY t_start) = 1 THEN base
                        ELSE base || '-' || row_number() OVER (PARTITION BY vehicle_id, base ORDER BY t_start) END
                       AS trip_id,
                   n_points < ? OR epoch(t_end) - epoch(t_start) < ? AS short
            FROM named
            """,
            [min_points, min_duration_s],
        )
        con.execute(
            """
            CREATE OR REPLACE TEMP TABLE _kerb_trips AS
            SELECT n.vehicle_id, n.trip_id, n.t_start, n.t_end, n.n_points, n.short,
                   coalesce(o.matched AND o.t_start = n.t_start AND o.t_end = n.t_end
                            AND o.n_points = n.n_points, FALSE) AS matched,
                   n.split_reason, n.seq
            FROM _kerb_new_trips n LEFT JOIN trips o ON o.vehicle_id = n.vehicle_id AND o.trip_id = n.trip_id
            """
        )
        con.execute("DELETE FROM trips USING _kerb_win w WHERE trips.vehicle_id = w.vehicle_id "
                    "AND trips.t_start BETWEEN w.lo AND w.hi")
        con.execute(
            "INSERT INTO trips (vehicle_id, trip_id, t_start, t_end, n_points, short, matched, split_reason) "
            "SELECT vehicle_id, trip_id, t_start, t_end, n_points, short, matched, split_reason FROM _kerb_trips"
        )
        con.execute(
            """
            UPDATE gps_points SET trip_id = m.trip_id
            FROM (SELECT p.vehicle_id, p.t, k.trip_id FROM _kerb_pts p
                  JOIN _kerb_trips k ON k.vehicle_id = p.vehicle_id AND k.seq = p.seq) m
            WHERE gps_points.vehicle_id = m.vehicle_id AND gps_points.t = m.t
              AND gps_points.trip_id IS DISTINCT FROM m.trip_id AND gps_points.vehicle_id IN """ + in_veh,
            vehicles,
        )
        # The constant bounds let DuckDB skip the row groups outside all windows (zone maps);
        # without them this update scanned the fleet's whole CAN history for every file.
        w_lo, w_hi = con.execute("SELECT min(lo), max(hi) FROM _kerb_win").fetchone()
        # Each signal row in a window gets the trip that contains its second, or NULL. A vehicle's
        # trips do not overlap, so the containing trip is the last one starting at or before the
        # row (an ASOF join, one pass) if the row is not past its end; only changed rows are written.
        con.execute(
            """
            UPDATE can_signals SET trip_id = m.trip_id
            FROM (SELECT c.rid, CASE WHEN c.t <= k.t_end THEN k.trip_id END AS trip_id, c.trip_id AS old
                  FROM (SELECT rowid AS rid, vehicle_id, t, trip_id FROM can_signals c
                        WHERE c.t BETWEEN ? AND ? AND c.vehicle_id IN """ + in_veh + """
                          AND EXISTS (SELECT 1 FROM _kerb_win w WHERE w.vehicle_id = c.vehicle_id
                                      AND c.t BETWEEN w.lo AND w.hi)) c
                  ASOF LEFT JOIN _kerb_trips k ON k.vehicle_id = c.vehicle_id AND c.t >= k.t_start) m
            WHERE can_signals.rowid = m.rid AND m.trip_id IS DISTINCT FROM m.old
            """, [w_lo, w_hi, *vehicles]
        )
        con.execute(
            """
            DELETE FROM matched_segments
            WHERE vehicle_id IN (SELECT vehicle_id FROM _kerb_veh)
              AND (vehicle_id, trip_id) NOT IN (SELECT vehicle_id, trip_id FROM trips WHERE matched)
            """
        )
        n, short, unmatched = con.execute(
            "SELECT count(*), count(*) FILTER (WHERE short), count(*) FILTER (WHERE NOT matched) FROM _kerb_trips"
        ).fetchone()
    finally:
        con.unregister("_kerb_veh")
        try:
            for t in ("_kerb_win", "_kerb_pts", "_kerb_new_trips", "_kerb_trips"):
                con.execute(f"DROP TABLE IF EXISTS {t}")
        except duckdb.Error:
            pass  # the transaction already failed: the rollback drops them, keep the first error
    return {"trips": int(n), "short_trips": int(short), "trips_unmatched": int(unmatched)}


# Per fix: why a new trip starts here (gap / ignition / source trip), then the running trip
# number. Ignition-off events are counted with an ASOF join: a trip boundary lies between two
# fixes when the count of off events differs between them.
_SPLIT_SQL = """
CREATE OR REPLACE TEMP TABLE _kerb_pts AS
WITH off AS (
    SELECT vehicle_id, t, row_number() OVER (PARTITION BY vehicle_id ORDER BY t) AS k
    FROM (SELECT vehicle_id, t, ignition_on,
                 lag(ignition_on) OVER (PARTITION BY vehicle_id ORDER BY t) AS prev_on
          FROM can_signals
          WHERE vehicle_id IN {in_veh} AND ignition_on IS NOT NULL)
    WHERE NOT ignition_on AND prev_on
), p AS (
    SELECT g.vehicle_id, g.t, g.source_trip, coalesce(o.k, 0) AS k
    FROM (SELECT g.vehicle_id, g.t, g.source_trip FROM gps_points g
          JOIN _kerb_win w ON w.vehicle_id = g.vehicle_id AND g.t BETWEEN w.lo AND w.hi
          WHERE g.vehicle_id IN {in_veh}) g
    ASOF LEFT JOIN off o ON o.vehicle_id = g.vehicle_id AND g.t >= o.t
), l AS (
    SELECT *, lag(t) OVER w AS prev_t, lag(source_trip) OVER w AS prev_trip, lag(k) OVER w AS prev_k
    FROM p WINDOW w AS (PARTITION BY vehicle_id ORDER BY t)
), r AS (
    SELECT vehicle_id, t,
           CASE WHEN prev_t IS NULL THEN 'start'
                WHEN epoch(t) - epoch(prev_t) > ? THEN 'gap'
                WHEN k <> prev_k THEN 'ignition off'
                WHEN source_trip IS NOT NULL AND prev_trip IS NOT NULL AND source_trip <> prev_trip THEN 'source trip'
           END AS reason
    FROM l
)
SELECT vehicle_id, t, reason,
       sum(CASE WHEN reason IS NULL THEN 0 ELSE 1 END) OVER (PARTITION BY vehicle_id ORDER BY t
           ROWS BETWEEN UNBOUNDED PRECEDING AND CURRENT ROW) AS seq
FROM r
"""
