"""f_s: traffic flow on each segment relative to the other segments (the paper's Problem 3).

Two sources, one convention: for every hour of day (0-23) the flow of a segment is its
vehicle count divided by the mean count over the segments that have any traffic in that
hour, so f_s = 1 is an average road, 2 twice as busy. Segments with no observation get no
row (unknown; the planner treats a missing f_s as 1, the neutral weight).

* ``fleet`` — traversals in ``matched_segments`` of all vehicles, by the hour of entry.
* ``edgedata`` — SUMO edgeData vehicle counts (``entered`` + ``departed``) carried to
  segments through ``segment_sumo``.
"""

from __future__ import annotations

from pathlib import Path

import duckdb
import pandas as pd

from pipeline.db import insert_frame
from pipeline.ingest.density import edgedata


def relative(counts: pd.DataFrame) -> pd.DataFrame:
    """segment_id, hour, count -> segment_id, hour, flow (count / mean positive count of the hour)."""
    c = counts[counts["count"] > 0].copy()
    if c.empty:
        return pd.DataFrame(columns=["segment_id", "hour", "flow"])
    c["flow"] = c["count"] / c.groupby("hour")["count"].transform("mean")
    return c[["segment_id", "hour", "flow"]]


def fleet_counts(con: duckdb.DuckDBPyConnection) -> pd.DataFrame:
    """Traversals per segment and hour of day from every vehicle's matched trips."""
    return con.execute(
        """SELECT segment_id, CAST(hour(t_enter) AS INTEGER) AS hour, count(*)::DOUBLE AS count
           FROM matched_segments WHERE t_enter IS NOT NULL GROUP BY ALL"""
    ).df()


def edgedata_counts(con: duckdb.DuckDBPyConnection, path: str | Path) -> tuple[pd.DataFrame, list[str]]:
    """Vehicles per hour per segment from SUMO edgeData, and the SUMO edges with no segment."""
    per_edge = edgedata.edge_counts_per_hour(edgedata.read_edgedata(path))
    seg, unknown, _ = edgedata.to_segments(con, per_edge)
    return seg.rename(columns={"value": "count"}), unknown


def write_flow(con: duckdb.DuckDBPyConnection, flow: pd.DataFrame, source: str) -> int:
    """Replace the rows of ``source`` in ``segment_flow`` by ``flow``; returns rows written."""
    con.execute("DELETE FROM segment_flow WHERE source = ?", [source])
    if flow.empty:
        return 0
    d = flow.assign(source=source)[["segment_id", "hour", "flow", "source"]]
    # A simulated count (edgedata) of the whole traffic beats the fleet's own sample: fleet
    # rows never overwrite it.
    verb = "INSERT OR IGNORE" if source == "fleet" else "INSERT OR REPLACE"
    insert_frame(con, "segment_flow", d, ["segment_id", "hour", "flow", "source"],
                 "segment_id, CAST(hour AS INTEGER), flow, source", verb=verb)
    return len(d)


def fleet_flow(con: duckdb.DuckDBPyConnection) -> dict:
    """Recompute the ``fleet`` flows from all matched trips (call inside a stage run)."""
    f = relative(fleet_counts(con))
    n = write_flow(con, f, "fleet")
    return {"flow_rows": n, "flow_segments": int(f["segment_id"].nunique()) if n else 0}
