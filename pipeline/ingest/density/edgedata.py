"""SUMO ``edgeData`` (meandata) output, read and carried over to kerb segments.

SUMO writes per interval one ``<edge>`` element with counters such as ``entered``,
``departed``, ``left``, ``arrived`` and ``sampledSeconds``; with ``detectPersons="walk"``
the same counters count walking persons. A segment gets the counts of the SUMO edges that
overlap it (``segment_sumo``), averaged by overlap length: everyone moving along an edge
moves along every segment the edge covers. Junction-internal edges (``:...``) have no
segment and are skipped (reported, not counted).
"""

from __future__ import annotations

from pathlib import Path

import duckdb
import pandas as pd

from pipeline.errors import InputFileError
from pipeline.ingest.xmlio import xml_events


def read_edgedata(path: str | Path) -> pd.DataFrame:
    """Edge counts per interval from an edgeData XML file.

    Returns
    -------
    pandas.DataFrame
        edge_id, begin_s, end_s, passed (entered + departed: how many started moving along
        the edge in the interval), sampled_s (sampledSeconds). ``attrs["lines_over_cap"]``:
        lines over the line cap, skipped (the caller quarantines them).

    Raises
    ------
    InputFileError
        Not XML, a DTD/entity declaration, over the caps of :mod:`pipeline.ingest.xmlio`, or no
        ``<interval>/<edge>`` elements.
    """
    rows = []
    over = 0
    try:
        # capped, regular files only, no DTD/entities, bounded depth (pipeline.ingest.xmlio)
        with xml_events(path, "SUMO edgeData XML") as events:
            for event, el in events:
                over += event == "overlong"
                if event != "end" or el.tag != "interval":
                    continue
                b, e = float(el.get("begin", 0)), float(el.get("end", 0))
                for ed in el.iter("edge"):
                    a = ed.attrib
                    passed = float(a.get("entered", 0) or 0) + float(a.get("departed", 0) or 0)
                    rows.append((a.get("id"), b, e, passed, float(a.get("sampledSeconds", 0) or 0)))
                el.clear()
    except ValueError as ex:
        raise InputFileError(path, f"edgeData attribute is not a number: {ex}") from None
    if not rows:
        raise InputFileError(path, "no <interval><edge .../></interval> elements (not SUMO edgeData output)")
    df = pd.DataFrame(rows, columns=["edge_id", "begin_s", "end_s", "passed", "sampled_s"])
    df.attrs["lines_over_cap"] = over  # one <edge> each (SUMO writes one a line): not read, quarantined
    return df


def edge_counts_per_hour(df: pd.DataFrame) -> pd.DataFrame:
    """Mean count per hour of the day (0-23) and edge: intervals are put in the hour they begin.

    Counts of intervals shorter or longer than an hour are scaled to one hour.
    """
    d = df.copy()
    dur = (d["end_s"] - d["begin_s"]).clip(lower=1e-9)
    d["per_h"] = d["passed"] * 3600.0 / dur
    d["hour"] = ((d["begin_s"] // 3600) % 24).astype(int)
    # Several days (or several sub-hour intervals) of the same hour of day: mean rate.
    return d.groupby(["edge_id", "hour"], as_index=False)["per_h"].mean()


def to_segments(con: duckdb.DuckDBPyConnection, per_edge: pd.DataFrame, value: str = "per_h") -> tuple[pd.DataFrame, list[str], int]:
    """Carry edge values over to segments through ``segment_sumo``.

    Returns
    -------
    (pandas.DataFrame, list of str, int)
        segment_id, hour, value (overlap-weighted mean over the segment's edges); the SUMO
        edge ids that map to no segment (not internal); the number of internal-edge rows skipped.
    """
    internal = per_edge["edge_id"].astype(str).str.startswith(":")
    n_internal = int(internal.sum())
    pe = per_edge[~internal]
    m = con.execute("SELECT segment_id, sumo_edge_id, coalesce(overlap_m, 1.0) AS w FROM segment_sumo").df()
    j = pe.merge(m, left_on="edge_id", right_on="sumo_edge_id", how="left")
    unknown = sorted(set(j.loc[j["segment_id"].isna(), "edge_id"].astype(str)))
    j = j.dropna(subset=["segment_id"])
    j["wv"] = j["w"] * j[value]
    g = j.groupby(["segment_id", "hour"], as_index=False)[["wv", "w"]].sum()
    g["value"] = g["wv"] / g["w"]
    return g[["segment_id", "hour", "value"]], unknown, n_internal
