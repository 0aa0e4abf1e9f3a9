"""The SUMO net of the same OSM (netconvert) and the segment <-> SUMO edge mapping.

The mapping works on sample points every ~4 m along each segment. A sample is assigned to the
nearest SUMO edge (lane shape of its first passenger lane) that

- lies within :data:`TOLERANCE_M` (SUMO shifts each direction off the OSM centre line by
  half the road width, and clips edges at junctions),
- runs the same way as the segment at that point,
- has the sample alongside it, not beyond one of its ends (netconvert clips edges at
  junctions, so the last metres of a segment often lie in the junction; see
  :func:`_drop_past_end`), and
- carries one of the segment's OSM way ids (netconvert names edges ``123#0``, ``-123#1`` after
  way 123 and writes the original ids as ``origId``); an edge of another way is only taken when
  no way-matched edge is in reach (e.g. netconvert merged or renamed edges at joined junctions),
  and never on an edge that carries its own way's segments (see
  :func:`_drop_foreign_on_own_edges`).

Consecutive samples on the same edge become one ``segment_sumo`` row with the covered range in
both frames: ``seg_start_m..seg_end_m`` (segment metres) and ``edge_start_m..edge_end_m``
(metres along the SUMO lane, the positions ``traci.vehicle.getLanePosition`` reports).
"""

from __future__ import annotations

import os
import re
import subprocess
from pathlib import Path

import numpy as np
import pandas as pd
import shapely
from shapely.geometry import LineString

from pipeline.errors import KerbError
from pipeline.geometry import to_metric
from pipeline.progress import step
from pipeline.sumo import sumo_binary

#: netconvert options: a realistic urban net where pedestrians can walk (sidewalks, crossings).
NETCONVERT_OPTIONS = [
    "--xml-validation", "never",
    "--geometry.remove",
    "--ramps.guess",
    "--junctions.join",
    "--tls.guess-signals", "--tls.discard-simple", "--tls.join",
    "--roundabouts.guess",
    "--output.original-names",
    "--osm.sidewalks", "--sidewalks.guess", "--crossings.guess",
    # cars and people only: railways and waterways are not part of kerb's world
    "--keep-edges.by-vclass", "passenger,pedestrian",
    "--proj.utm",
    "--no-warnings", "true",
]

#: Largest distance (m) between a segment sample and a SUMO lane it may be mapped to.
TOLERANCE_M = 15.0
#: Sample spacing (m) along segments for the mapping.
SAMPLE_STEP_M = 4.0
#: How far (m) beyond a lane's end a sample may lie and still be mapped onto that lane.
PAST_END_M = 1.0
_WAY_MISMATCH_PENALTY = 2 * TOLERANCE_M
_EMPTY_MAPPING = pd.DataFrame(columns=["segment_id", "sumo_edge_id", "overlap_m", "seg_start_m", "seg_end_m",
                                       "edge_start_m", "edge_end_m", "mean_dist_m", "way_match"])


def build_sumo_net(osm_xml: Path, out_path: Path) -> Path:
    """Run netconvert on an OSM XML file.

    Parameters
    ----------
    osm_xml : Path
        Full OSM XML (all ways: sidewalks, footways and signals matter to SUMO).
    out_path : Path
        Where the ``.net.xml`` goes.

    Raises
    ------
    KerbError
        When netconvert fails (its first error line is reported).
    """
    # pyproj: start-up time; only this projection needs it
    import pyproj

    out_path.parent.mkdir(parents=True, exist_ok=True)
    cmd = [str(sumo_binary("netconvert")), "--osm-files", str(osm_xml), "-o", str(out_path), *NETCONVERT_OPTIONS]
    # netconvert links PROJ but the wheel has no proj.db; pyproj ships one (silences warnings)
    env = dict(os.environ, PROJ_DATA=pyproj.datadir.get_data_dir())
    cp = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if cp.returncode != 0 or not out_path.exists():
        lines = [ln for ln in (cp.stderr + cp.stdout).splitlines() if "rror" in ln] or cp.stderr.splitlines() or ["?"]
        raise KerbError(f"{osm_xml}: netconvert failed: {lines[0].strip()}")
    return out_path


def _allows_passenger(lane) -> bool:
    return lane.allows("passenger")


_WAY_RX = re.compile(r"^-?(\d+)")


def sumo_edge_table(net) -> pd.DataFrame:
    """Drivable non-internal SUMO edges with their passenger lane shape and OSM way ids.

    Returns
    -------
    pandas.DataFrame
        ``sumo_edge_id, lane_length_m, shape`` (LineString in net XY), ``way_ids`` (set).
    """
    rows = []
    for e in net.getEdges(withInternal=False):
        lanes = [ln for ln in e.getLanes() if _allows_passenger(ln)]
        if not lanes:
            continue
        lane = lanes[0]
        ways: set[int] = set()
        for src in [lane.getParam("origId"), e.getParam("origId")]:
            if src:
                ways.update(int(t) for t in re.findall(r"-?\d+", src) if t.lstrip("-"))
        m = _WAY_RX.match(e.getID())
        if m:
            ways.add(int(m.group(1)))
        ways = {abs(w) for w in ways}
        shape = lane.getShape()
        if len(shape) < 2:
            continue
        rows.append((e.getID(), float(lane.getLength()), LineString(shape), ways))
    return pd.DataFrame(rows, columns=["sumo_edge_id", "lane_length_m", "shape", "way_ids"])


def lonlat_to_net_xy(net, geoms_ll: np.ndarray) -> np.ndarray:
    """Transform WGS84 geometries into the net's XY (its projection plus ``netOffset``)."""
    proj = net._location["projParameter"]
    dx, dy = net.getLocationOffset()
    tr = to_metric(proj)

    def f(xy):
        x, y = tr.transform(xy[:, 0], xy[:, 1])
        return np.column_stack([np.asarray(x) + dx, np.asarray(y) + dy])

    return shapely.transform(geoms_ll, f)


def map_segments_to_sumo(seg: pd.DataFrame, net) -> pd.DataFrame:
    """Map segments onto SUMO edges (see module docstring).

    Parameters
    ----------
    seg : pandas.DataFrame
        ``segment_id, length_m, osm_way_ids, geometry`` (WKB, WGS84).
    net : sumolib.net.Net

    Returns
    -------
    pandas.DataFrame
        Rows of ``segment_sumo``: ``segment_id, sumo_edge_id, overlap_m, seg_start_m, seg_end_m,
        edge_start_m, edge_end_m, mean_dist_m, way_match``.
    """
    step(f"mapping {len(seg):,} segments onto SUMO edges")
    edges = sumo_edge_table(net)
    if edges.empty:
        return _EMPTY_MAPPING.copy()
    shapes = np.array(edges["shape"].tolist(), dtype=object)
    shape_len = shapely.length(shapes)
    seg_xy = lonlat_to_net_xy(net, shapely.from_wkb(seg["geometry"].to_numpy()))
    xy_len = shapely.length(seg_xy)

    # Samples at the middle of equal intervals of each segment.
    n_s = np.maximum(2, np.ceil(xy_len / SAMPLE_STEP_M)).astype(int)
    s_seg = np.repeat(np.arange(len(seg)), n_s)
    s_j = np.concatenate([np.arange(k) for k in n_s])
    frac = (s_j + 0.5) / n_s[s_seg]
    d = frac * xy_len[s_seg]
    probe = np.minimum(1.0, 0.25 * xy_len[s_seg] / n_s[s_seg] + 0.05)
    pts = shapely.line_interpolate_point(seg_xy[s_seg], d)
    pts_a = shapely.line_interpolate_point(seg_xy[s_seg], np.maximum(d - probe, 0))
    pts_b = shapely.line_interpolate_point(seg_xy[s_seg], np.minimum(d + probe, xy_len[s_seg]))

    tree = shapely.STRtree(shapes)
    pair_seg, pair_edge = tree.query(seg_xy, predicate="dwithin", distance=TOLERANCE_M)
    if len(pair_seg) == 0:
        return _EMPTY_MAPPING.copy()
    # Expand (segment, edge) pairs to (sample, edge) rows.
    first_sample = np.concatenate([[0], np.cumsum(n_s)[:-1]])
    reps = n_s[pair_seg]
    row_edge = np.repeat(pair_edge, reps)
    row_sample = np.repeat(first_sample[pair_seg], reps) + np.concatenate([np.arange(k) for k in reps])
    dist = shapely.distance(pts[row_sample], shapes[row_edge])
    pos = shapely.line_locate_point(shapes[row_edge], pts[row_sample])
    # Same direction: the lane's tangent at the projected point against the segment's tangent
    # (projections clamp at the lane's ends, where SUMO clips edges at junctions, so compare
    # directions, not projected positions).
    L_e = shape_len[row_edge]
    e_a = shapely.get_coordinates(shapely.line_interpolate_point(shapes[row_edge], np.clip(pos - 1.0, 0, L_e)))
    e_b = shapely.get_coordinates(shapely.line_interpolate_point(shapes[row_edge], np.clip(pos + 1.0, 0, L_e)))
    s_a = shapely.get_coordinates(pts_a[row_sample])
    s_b = shapely.get_coordinates(pts_b[row_sample])
    ev, sv = e_b - e_a, s_b - s_a
    cos = (ev * sv).sum(axis=1) / np.maximum(np.linalg.norm(ev, axis=1) * np.linalg.norm(sv, axis=1), 1e-9)
    forward = cos > 0.5
    seg_ways = [set(w) for w in seg["osm_way_ids"]]
    edge_ways = edges["way_ids"].tolist()
    pair_match = np.array([bool(seg_ways[s] & edge_ways[e]) for s, e in zip(pair_seg, pair_edge)], dtype=bool)
    way_match = np.repeat(pair_match, reps)
    # A sample beyond a lane's end (SUMO clips edges at junctions) projects onto the end point
    # (see _drop_past_end).
    proj = shapely.get_coordinates(shapely.line_interpolate_point(shapes[row_edge], pos))
    unit = ev / np.maximum(np.linalg.norm(ev, axis=1, keepdims=True), 1e-9)
    along = ((shapely.get_coordinates(pts[row_sample]) - proj) * unit).sum(axis=1)
    past_end = ((pos <= 0.5) & (along < -PAST_END_M)) | ((pos >= L_e - 0.5) & (along > PAST_END_M))
    ok = (dist <= TOLERANCE_M) & forward
    cand = pd.DataFrame({
        "sample": row_sample[ok], "edge": row_edge[ok], "dist": dist[ok], "pos": pos[ok], "way_match": way_match[ok],
        "past_end": past_end[ok], "cost": dist[ok] + np.where(way_match[ok], 0.0, _WAY_MISMATCH_PENALTY),
    })
    best = cand.sort_values(["sample", "cost", "edge"]).drop_duplicates("sample", keep="first").sort_values("sample")

    best["seg"] = s_seg[best["sample"].to_numpy()]
    best["j"] = s_j[best["sample"].to_numpy()]
    # runs: consecutive samples of one segment on one edge
    new_run = (best["seg"].diff() != 0) | (best["edge"].diff() != 0) | (best["j"].diff() != 1)
    best["run"] = new_run.cumsum()
    runs = best.groupby("run").agg(seg=("seg", "first"), edge=("edge", "first"), j0=("j", "min"), j1=("j", "max"),
                                   p0=("pos", "first"), p1=("pos", "last"), dist=("dist", "mean"),
                                   way_match=("way_match", "first"), n=("j", "size"),
                                   past_end=("past_end", "all"))
    # a lone sample on another edge inside a longer segment is noise (a lane crossing), not a mapping
    runs = runs[(runs["n"] > 1) | (n_s[runs["seg"].to_numpy()] <= 3)]
    seg_len = seg["length_m"].to_numpy()
    step_m = seg_len[runs["seg"].to_numpy()] / n_s[runs["seg"].to_numpy()]
    e_idx = runs["edge"].to_numpy()
    scale = edges["lane_length_m"].to_numpy()[e_idx] / np.maximum(shape_len[e_idx], 1e-9)
    half = 0.5 * step_m * (xy_len[runs["seg"].to_numpy()] / np.maximum(seg_len[runs["seg"].to_numpy()], 1e-9))
    e0 = np.clip(runs["p0"].to_numpy() - half, 0, shape_len[e_idx]) * scale
    e1 = np.clip(runs["p1"].to_numpy() + half, 0, shape_len[e_idx]) * scale
    out = pd.DataFrame({
        "segment_id": seg["segment_id"].to_numpy()[runs["seg"].to_numpy()],
        "sumo_edge_id": edges["sumo_edge_id"].to_numpy()[e_idx],
        "seg_start_m": runs["j0"].to_numpy() * step_m,
        "seg_end_m": (runs["j1"].to_numpy() + 1) * step_m,
        "edge_start_m": e0,
        "edge_end_m": e1,
        "mean_dist_m": runs["dist"].to_numpy(),
        "way_match": runs["way_match"].to_numpy(),
        "past_end": runs["past_end"].to_numpy(),
    })
    out["overlap_m"] = out["seg_end_m"] - out["seg_start_m"]
    # One row per (segment, edge): the rare second visit of an edge widens the range.
    out = out.groupby(["segment_id", "sumo_edge_id"], as_index=False, sort=True).agg(
        overlap_m=("overlap_m", "sum"), seg_start_m=("seg_start_m", "min"), seg_end_m=("seg_end_m", "max"),
        edge_start_m=("edge_start_m", "min"), edge_end_m=("edge_end_m", "max"),
        mean_dist_m=("mean_dist_m", "mean"), way_match=("way_match", "max"), past_end=("past_end", "min"),
    )
    out = _drop_foreign_on_own_edges(_drop_past_end(out))
    out = _untangle_edge_ranges(out)
    return out[["segment_id", "sumo_edge_id", "overlap_m", "seg_start_m", "seg_end_m",
                "edge_start_m", "edge_end_m", "mean_dist_m", "way_match"]]


def _drop_foreign_on_own_edges(out: pd.DataFrame) -> pd.DataFrame:
    """Drop the rows of other ways' segments on an edge that carries its own way's segments.

    Such rows come from joined junctions: netconvert merges a cluster of OSM nodes into one
    junction, so the short OSM connectors inside it get no SUMO edge, and the edges that reach
    into the cluster run alongside them for a few metres. The samples of a connector then fall
    back onto a neighbouring edge of another way, and a car on that edge's tail would be put on
    a connector that leaves the junction another way (e.g. the first metres of the side street
    it is about to cross). The edge's positions belong to its own way's segments; the
    connectors stay unmapped, like junction-internal lanes (the simulator's truth puts the
    connector it drove back from the segment graph and the car's positions). An edge without
    any way-matched row (netconvert renamed or merged it) keeps its rows.
    """
    own = out.groupby("sumo_edge_id")["way_match"].transform("max").astype(bool)
    return out[out["way_match"].astype(bool) | ~own].reset_index(drop=True)


def _drop_past_end(out: pd.DataFrame) -> pd.DataFrame:
    """Drop the rows of segments that lie wholly beyond an edge's end, where the edge has others.

    netconvert clips edges at junctions, so a segment's last metres often lie in the junction;
    their samples project onto the end point of the lane that starts (or ends) there, and would
    give that lane's first (or last) metre to a segment on the far side of the junction - the
    very position a car entering the edge from the junction is put at. On an edge that carries
    segments alongside it, such a sliver is dropped; on an edge that only carries slivers (a
    stub of a few decimetres between two close junctions inside one long segment) it is the
    only mapping the edge has and stays.
    """
    own = ~out["past_end"].astype(bool)
    has_own = own.groupby(out["sumo_edge_id"]).transform("max")
    return out[own | ~has_own].drop(columns="past_end").reset_index(drop=True)


def _untangle_edge_ranges(out: pd.DataFrame) -> pd.DataFrame:
    """Make the ranges of consecutive segments on one SUMO edge meet at one position.

    Sampling, the half-step margins and clamping at a clipped edge end let neighbouring ranges
    overlap by a few metres; a position must belong to one segment, so each overlap is split at
    its middle (never beyond either range's other end).
    """
    out = out.sort_values(["sumo_edge_id", "edge_start_m", "edge_end_m", "segment_id"], ignore_index=True)
    e0 = out["edge_start_m"].to_numpy().copy()
    e1 = out["edge_end_m"].to_numpy().copy()
    edge = out["sumo_edge_id"].to_numpy()
    for i in range(len(out) - 1):
        if edge[i] == edge[i + 1] and e1[i] > e0[i + 1]:
            b = min(max(0.5 * (e1[i] + e0[i + 1]), e0[i]), e1[i + 1])
            e1[i], e0[i + 1] = b, b
    out["edge_start_m"], out["edge_end_m"] = e0, e1
    return out.sort_values(["segment_id", "seg_start_m"], ignore_index=True)
