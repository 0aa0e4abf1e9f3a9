"""d_s: pedestrian density per segment and hour, from counters, SUMO, or a plain table.

Three inputs, one result (``pedestrian_density``: persons per hour along a segment, by hour
of day 0-23; the footfall input also fills ``pedestrian_density_week``, hour of week 0-167):

* ``footfall`` — the Dublin City Council layout (:mod:`pipeline.ingest.density.footfall`). Each
  counter's hourly mean is spread over the segments around it with a Gaussian distance
  kernel K(d) = exp(-d² / 2σ²), σ = 150 m, cut off at 3σ = 450 m::

      d_s(h) = Σ_c K(d_sc) x_c(h) / max(1, Σ_c K(d_sc))

  over the counters c with a reading at hour h. A segment right at one counter gets that
  counter's count, a segment further away a decaying share of it, and a segment between
  several counters a distance-weighted average (overlapping kernels are not double
  counted). Segments farther than the cut-off from every counter get no row: their
  density is unknown, not zero.
* ``edgedata`` — SUMO edgeData XML with ``detectPersons="walk"``: persons per hour passing
  along each edge, carried to segments by ``segment_sumo`` (:mod:`pipeline.ingest.density.edgedata`).
* ``csv`` — ``segment_id,hour,persons``.

A city without counts gets the OpenStreetMap proxy instead (:mod:`pipeline.ingest.density.osm`,
``kerb ingest density --from-osm``): places near each segment shaped over the day.

Bad input never becomes a silent zero: unknown counter names, locations without counts,
non-numeric or negative counts, segments that do not exist and out-of-range hours are
quarantined with a reason (good rows go on) and reported in the result.
"""

from __future__ import annotations

import hashlib
import math
from pathlib import Path

import duckdb
import numpy as np
import pandas as pd

from pipeline.db import insert_frame, stage_run
from pipeline.errors import InputFileError, KerbError
from pipeline.ingest.files import is_ingested, quarantine, record_file
from pipeline.network.store import metric_crs, segments_frame
from pipeline.network.sumo_lookup import load_sumo_net
from pipeline.safeio import file_sha256
from pipeline.ingest.textio import OVERLONG, bad_line_reason, check_header_width, csv_with_header, head_bytes
from pipeline.ingest.density import edgedata, footfall

SIGMA_M = 150.0
CUTOFF_M = 3 * SIGMA_M
NAME_RADIUS_M = 50.0
FORMATS = ("footfall", "csv", "edgedata")


def detect_format(path: Path) -> str:
    """``edgedata`` for XML, ``csv`` for a ``segment_id,...`` header, else ``footfall``."""
    head = head_bytes(path, 4096).decode("utf-8-sig", errors="replace").lstrip()  # regular files only, gunzipped
    if head.startswith("<"):
        return "edgedata"
    first = head.splitlines()[0].lower() if head else ""
    if first.startswith("segment_id"):
        return "csv"
    if first.startswith("time"):
        return "footfall"
    raise InputFileError(path, "unknown pedestrian file layout (expected footfall CSV, segment_id,hour,persons CSV, or edgeData XML; use --format)")


def _segment_geometries(con: duckdb.DuckDBPyConnection):
    """Segments in the network's metric CRS (segment_id, name, geometry)."""
    return segments_frame(con)[["segment_id", "name", "geometry"]].to_crs(metric_crs(con))


def kernel_weights(con: duckdb.DuckDBPyConnection, points: pd.DataFrame, sigma_m: float = SIGMA_M,
                   cutoff_m: float = CUTOFF_M) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Kernel weight of every (counter, segment) pair within ``cutoff_m``.

    Parameters
    ----------
    points : pandas.DataFrame
        counter, lat, lon.

    Returns
    -------
    (pandas.DataFrame, pandas.DataFrame)
        counter, segment_id, distance_m, w; and per counter its nearest segment
        (counter, nearest_segment_id, nearest_name, distance_m, n_segments, names_within_50m).
    """
    # geopandas: start-up time; only the spatial joins need it
    import geopandas as gpd

    segs = _segment_geometries(con)
    pts = gpd.GeoSeries(gpd.points_from_xy(points["lon"], points["lat"]), crs=4326).to_crs(segs.crs)
    tree = segs.sindex
    rows, near = [], []
    geoms = segs.geometry.to_numpy()
    for k, (name, pt) in enumerate(zip(points["counter"], pts)):
        idx = tree.query(pt, predicate="dwithin", distance=cutoff_m)
        d = np.array([geoms[i].distance(pt) for i in idx])
        for i, dist in zip(idx, d):
            rows.append((name, segs["segment_id"].iat[i], float(dist), math.exp(-dist**2 / (2 * sigma_m**2))))
        if len(idx):
            j = idx[int(np.argmin(d))]
            # Street names close by: the spot check that a counter lands on the street it is named after.
            close = sorted({str(segs["name"].iat[i]) for i, x in zip(idx, d) if x <= NAME_RADIUS_M and segs["name"].iat[i]})
            near.append((name, segs["segment_id"].iat[j], segs["name"].iat[j], float(d.min()), len(idx), close))
        else:
            near.append((name, None, None, None, 0, []))
    return (pd.DataFrame(rows, columns=["counter", "segment_id", "distance_m", "w"]),
            pd.DataFrame(near, columns=["counter", "nearest_segment_id", "nearest_name", "distance_m", "n_segments",
                                        "names_within_50m"]))


def spread(weights: pd.DataFrame, profile: pd.DataFrame, key: str) -> pd.DataFrame:
    """d_s per segment and ``key`` (hour or how): Σ K x / max(1, Σ K) over counters with a reading."""
    j = weights.merge(profile[["counter", key, "persons"]], on="counter")
    j["wx"] = j["w"] * j["persons"]
    g = j.groupby(["segment_id", key], as_index=False)[["wx", "w"]].sum()
    g["persons"] = g["wx"] / g["w"].clip(lower=1.0)
    return g[["segment_id", key, "persons"]]


def from_footfall(con, path: Path, locations: Path, sigma_m: float = SIGMA_M, cutoff_m: float = CUTOFF_M):
    """(hourly frame, weekly frame, quarantine rows by file, facts) for a footfall file."""
    wide, bad = footfall.read_footfall(path)
    locs, bad_locs = footfall.read_locations(locations)
    pairs, no_loc, no_counts = footfall.match_counters(list(wide.columns), list(locs["name"]))
    bad += [(1, f"counter {c!r} has no location in {Path(locations).name}: its counts are not placed", c) for c in no_loc]
    loc_line = {n: i + 2 for i, n in enumerate(locs["name"])}
    bad_locs += [(loc_line.get(n), f"location {n!r} matches no counter column of {Path(path).name}", n) for n in no_counts]
    wide = wide[list(pairs)].rename(columns=pairs)
    day, week = footfall.hourly_profiles(wide)
    pts = locs[locs["name"].isin(pairs.values())].rename(columns={"name": "counter"})
    w, near = kernel_weights(con, pts, sigma_m, cutoff_m)
    near = near.assign(column=near["counter"].map({v: k for k, v in pairs.items()}))
    facts = {
        "counters_in_file": int(len(pairs) + len(no_loc)),
        "counters_placed": int((near["n_segments"] > 0).sum()),
        "counters_without_location": no_loc,
        "locations_without_counts": no_counts,
        "counters_off_network": list(near.loc[near["n_segments"] == 0, "counter"]),
        "readings": int(wide.notna().to_numpy().sum()),
        "missing_readings": int(wide.isna().to_numpy().sum()),
        "counters": near.to_dict("records"),
        "sigma_m": sigma_m,
        "cutoff_m": cutoff_m,
    }
    return spread(w, day, "hour"), spread(w, week, "how"), {path: bad, locations: bad_locs}, facts


def from_csv(con, path: Path):
    """(hourly frame, None, quarantine rows, facts) for a ``segment_id,hour,persons`` file."""
    known = {r[0] for r in con.execute("SELECT segment_id FROM segments").fetchall()}
    good, bad, seen = [], [], set()
    # capped reading core: a line over the cap or a malformed record is one quarantine row
    header, records = csv_with_header(path)
    check_header_width(str(path), len(header))
    header = [h.strip().lower() for h in header]
    if header[:3] != ["segment_id", "hour", "persons"]:
        raise InputFileError(path, f"expected header segment_id,hour,persons (got {','.join(header)[:200]!r})")
    for i, rec, err in records:
        if rec is None:
            bad.append((i, err, ""))
            continue
        raw = ",".join(rec)[:1000]
        if len(rec) < 3:
            bad.append((i, "expected 3 fields segment_id,hour,persons", raw))
            continue
        sid, h, p = rec[0].strip(), rec[1].strip(), rec[2].strip()
        try:
            hour, persons = int(h), float(p)
        except ValueError:
            bad.append((i, f"hour {h[:40]!r} / persons {p[:40]!r} is not a number", raw))
            continue
        reason = None
        if sid not in known:
            reason = f"segment {sid[:80]!r} does not exist in the network"
        elif not 0 <= hour <= 23:
            reason = f"hour {hour} out of range 0-23"
        elif not math.isfinite(persons) or persons < 0:
            reason = f"persons {p!r} is negative or not finite"
        elif (sid, hour) in seen:
            reason = f"segment {sid!r} hour {hour} given twice (first row kept)"
        if reason:
            bad.append((i, reason, raw))
            continue
        seen.add((sid, hour))
        good.append((sid, hour, persons))
    return pd.DataFrame(good, columns=["segment_id", "hour", "persons"]), None, {path: bad}, {"readings": len(good)}


def from_edgedata(con, path: Path):
    """(hourly frame, None, quarantine rows, facts) for SUMO person edgeData."""
    raw = edgedata.read_edgedata(path)
    per_edge = edgedata.edge_counts_per_hour(raw)
    seg, unmapped, n_internal = edgedata.to_segments(con, per_edge)
    # Walkers on footways and squares are real but off the drivable network (no segment):
    # reported. An edge the SUMO net does not have at all is bad input: quarantined.
    in_net = _sumo_edge_ids(con)
    unknown = [e for e in unmapped if in_net is None or e not in in_net]
    bad = [(None, f"SUMO edge {e!r} is not in the network's SUMO net nor mapped to a segment", e) for e in unknown]
    bad += [(None, bad_line_reason(OVERLONG.decode(), ""), "")] * raw.attrs.get("lines_over_cap", 0)
    facts = {"edges": int(per_edge["edge_id"].nunique()), "internal_edge_rows_skipped": n_internal,
             "edges_off_drivable_network": len(unmapped) - len(unknown),
             "unknown_edges": unknown, "readings": int(len(per_edge))}
    return seg.rename(columns={"value": "persons"}), None, {path: bad}, facts


def _sumo_edge_ids(con) -> set[str] | None:
    """Edge ids of the network's SUMO net, or None when there is none."""
    try:
        return {e.getID() for e in load_sumo_net(con).getEdges()}
    except KerbError:
        return None


def upsert_density(con, table: str, key: str, df: pd.DataFrame, source: str) -> int:
    """Insert (or replace, on the same segment and ``key``) ``df``'s rows (``segment_id``, ``key``,
    ``persons``) into ``table``, tagged ``source``; returns the rows written."""
    if df is None or df.empty:
        return 0
    d = df.assign(source=source)[["segment_id", key, "persons", "source"]]
    insert_frame(con, table, d, ["segment_id", key, "persons", "source"],
                 f"segment_id, CAST({key} AS INTEGER), persons, source", verb="INSERT OR REPLACE")
    return len(d)


def ingest_density(con: duckdb.DuckDBPyConnection, path, locations=None, fmt: str | None = None,
                   sigma_m: float = SIGMA_M, cutoff_m: float = CUTOFF_M) -> dict:
    """Bring one pedestrian file into ``pedestrian_density`` (one stage run, rerun-safe).

    Parameters
    ----------
    con : duckdb.DuckDBPyConnection
    path : path
        Footfall CSV, ``segment_id,hour,persons`` CSV or SUMO edgeData XML.
    locations : path, optional
        Counter locations (footfall only); default: ``footfall_counter_locations.csv``
        beside ``path``.
    fmt : {'footfall', 'csv', 'edgedata'}, optional
        Force the layout instead of detecting it.
    sigma_m, cutoff_m : float
        Distance kernel of the footfall placement.

    Returns
    -------
    dict
        files, files_skipped_as_already_ingested, rows_ok, rows_bad, format, segments,
        rows_written and per-format facts.
    """
    path = Path(path)
    sha = file_sha256(path)
    fmt = fmt or detect_format(path)
    if fmt not in FORMATS:
        raise KerbError(f"--format: unknown density format {fmt!r} (choose from {', '.join(FORMATS)})")
    if fmt == "footfall":
        locations = Path(locations) if locations else path.with_name("footfall_counter_locations.csv")
        if not locations.exists():
            raise InputFileError(locations, "counter locations file not found (give --locations LOCS.csv)")
        # Same counts with other counter locations are a new input: key on both files.
        sha = hashlib.sha256((sha + file_sha256(locations)).encode()).hexdigest()
    result = {"files": 1, "files_skipped_as_already_ingested": 0, "rows_ok": 0, "rows_bad": 0, "format": fmt}
    if is_ingested(con, sha, "density"):
        result.update(files=0, files_skipped_as_already_ingested=1)
        return result
    with stage_run(con, "ingest.density", {"path": str(path), "format": fmt, "locations": str(locations or "")}) as rec:
        if fmt == "footfall":
            hourly, weekly, bad, facts = from_footfall(con, path, locations, sigma_m, cutoff_m)
        elif fmt == "csv":
            hourly, weekly, bad, facts = from_csv(con, path)
        else:
            hourly, weekly, bad, facts = from_edgedata(con, path)
        n_bad = sum(quarantine(con, p, rows, sha, rec.run_id) for p, rows in bad.items())
        written = upsert_density(con, "pedestrian_density", "hour", hourly, fmt)
        written_w = upsert_density(con, "pedestrian_density_week", "how", weekly, fmt)
        rows_ok = int(facts.pop("readings", written))
        record_file(con, sha, path, "density", None, rows_ok, n_bad, rec.run_id)
        rec.rows_in, rec.rows_out = rows_ok + n_bad, written + written_w
        rec.message = f"{fmt}: {hourly['segment_id'].nunique() if len(hourly) else 0} segments, {n_bad} quarantined"
    result.update(rows_ok=rows_ok, rows_bad=n_bad, segments=int(hourly["segment_id"].nunique()) if len(hourly) else 0,
                  rows_written=written, rows_written_week=written_w, **facts)
    return result
