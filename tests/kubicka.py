"""The Kubicka et al. (2015) map-matching benchmark tracks through the normal kerb pipeline.

Each track folder of ``../shared/data/kubicka/NNNNNNNN/`` holds its own road network
(``.nodes``: ``lon<TAB>lat``, line number = node id; ``.arcs``: ``from<TAB>to``, line number =
arc id, a two-way road being two arcs), the GPS track (``.track``: ``lon lat t``) and the true
route (``.route``: arc ids in driving order).

The network becomes OSM XML (node id = line + 1, each arc a one-way ``highway=primary`` way with
id = arc id + 1, since OSM ids are positive) and goes through :func:`pipeline.network.build_network`
like any map. osmnx merges chains of arcs between junctions into one edge, so a segment carries
the arc ids of its whole edge (``osm_way_ids``); the true segments are therefore those whose
geometry lies on the true arcs among their own ways (overlap within 1 m), with the overlap as the
truth fraction. Their own ways only: those are the arcs of the segment's direction, so a road the
track drives both ways is true in each direction just where it was driven that way.
"""

from __future__ import annotations

import io
import tempfile
import time
import tracemalloc
from dataclasses import dataclass
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np
import pandas as pd
import shapely

from pipeline.geometry import to_metric
from pipeline.match.compact import MatchNetwork


@dataclass
class KubickaTrack:
    """One benchmark track on its own network."""

    name: str
    net: MatchNetwork
    t: np.ndarray
    lon: np.ndarray
    lat: np.ndarray
    truth: list[int]
    truth_fraction: list[float]


def track_dirs(root: Path) -> list[Path]:
    """Track folders in name order."""
    return sorted(p for p in root.iterdir() if p.is_dir())


def write_osm_xml(folder: Path, out: Path) -> Path:
    """Turn a track's ``.nodes``/``.arcs`` into an OSM XML file (one one-way way per arc)."""
    name = folder.name
    nodes = np.loadtxt(folder / f"{name}.nodes", ndmin=2)
    arcs = np.loadtxt(folder / f"{name}.arcs", dtype=np.int64, ndmin=2)
    with open(out, "w") as f:
        f.write("<?xml version='1.0' encoding='UTF-8'?>\n<osm version='0.6' generator='kerb-bench'>\n")
        for i, (lon, lat) in enumerate(nodes):
            f.write(f"<node id='{i + 1}' version='1' lat='{lat:.7f}' lon='{lon:.7f}'/>\n")
        for j, (a, b) in enumerate(arcs):
            f.write(f"<way id='{j + 1}' version='1'><nd ref='{a + 1}'/><nd ref='{b + 1}'/>"
                    f"<tag k='highway' v='primary'/><tag k='oneway' v='yes'/>"
                    f"<tag k='name' v={quoteattr(f'arc {j}')}/></way>\n")
        f.write("</osm>\n")
    return out


def load_track(folder: Path, workdir: Path | None = None) -> KubickaTrack:
    """Build the track's network with the kerb pipeline and map its true route to segments."""
    from pipeline.db import connect
    from pipeline.network import build_network

    name = folder.name
    work = Path(workdir or tempfile.mkdtemp(prefix=f"kubicka{name}-"))
    work.mkdir(parents=True, exist_ok=True)
    db = work / "kerb.duckdb"
    built = db.exists()  # a workdir kept from an earlier run already holds the network
    con = connect(db)
    try:
        if not built or not con.execute("SELECT count(*) FROM segments").fetchone()[0]:
            build_network(con, write_osm_xml(folder, work / f"{name}.osm"), max_segment_m=100.0,
                          build_sumo=False)
        net = MatchNetwork.from_db(con)
        ways = con.execute("SELECT segment_id, osm_way_ids FROM segments").df()
    finally:
        con.close()
    trk = np.loadtxt(folder / f"{name}.track", ndmin=2)
    route_arcs = np.loadtxt(folder / f"{name}.route", dtype=np.int64, ndmin=1)
    truth, frac = _truth_segments(folder, net, ways, route_arcs)
    return KubickaTrack(name=name, net=net, t=trk[:, 2], lon=trk[:, 0], lat=trk[:, 1], truth=truth,
                        truth_fraction=frac)


def _truth_segments(folder: Path, net: MatchNetwork, ways: pd.DataFrame, route_arcs: np.ndarray):
    """The segments the true route drives, in driving order, with the share of each that it drives.

    A segment is true where its geometry lies within 1 m of the true arcs *among its own ways*:
    its ways are the one-way arcs of its own direction, so a track that drives a road both ways
    (or one way here and the other way further on along the same merged edge) gives each
    direction's segments only the stretch driven in that direction.
    """
    name = folder.name
    nodes = np.loadtxt(folder / f"{name}.nodes", ndmin=2)
    arcs = np.loadtxt(folder / f"{name}.arcs", dtype=np.int64, ndmin=2)
    tf = to_metric(net.crs)
    x, y = tf.transform(nodes[:, 0], nodes[:, 1])
    true_arcs = np.unique(route_arcs)
    arc_lines = dict(zip((true_arcs + 1).tolist(), shapely.linestrings(np.stack(
        [np.column_stack([x[arcs[true_arcs, 0]], y[arcs[true_arcs, 0]]]),
         np.column_stack([x[arcs[true_arcs, 1]], y[arcs[true_arcs, 1]]])], axis=1))))
    way_of = dict(zip(ways["segment_id"], ways["osm_way_ids"]))
    zones: dict[tuple[int, ...], object] = {}  # the segments of one merged edge share their ways
    scored = []
    for i, sid in enumerate(net.segment_ids):
        w = way_of.get(sid)
        own = tuple(sorted({int(v) for v in (() if w is None else w)} & arc_lines.keys()))
        if not own:
            continue
        if own not in zones:
            zones[own] = shapely.union_all(shapely.buffer([arc_lines[a] for a in own], 1.0, cap_style="flat"))
        line = net.lines[i]
        share = shapely.length(shapely.intersection(line, zones[own])) / max(line.length, 1e-9)
        if share > 0.05:
            # Order along the route: position of the first true arc of the segment's ways.
            first = min(np.flatnonzero(np.isin(route_arcs + 1, np.asarray(own, dtype=np.int64))))
            scored.append((first, float(net.length[i] and share), i))
    scored.sort()
    return [i for _, _, i in scored], [min(1.0, f) for _, f, _ in scored]


# -- the car's online matcher on a track (tests/test_car_kubicka.py, python -m bench car) ----------
#: The car's geometry around a Kubicka track (m).
CORRIDOR_M = 400.0


def _pct(v, q):
    return float(np.percentile(np.asarray(v, float), q)) if len(v) else float("nan")


def corridor_geometry(con, net, lon, lat, corridor_m: float = CORRIDOR_M) -> bytes:
    """Geometry section of the segments within ``corridor_m`` of a track (no successors added:
    the corridor already holds the neighbours)."""
    import shapely

    from pipeline.car.geometry import encode

    xy = net.to_metric(lon, lat)
    track = shapely.buffer(shapely.linestrings(xy), corridor_m)
    near = [str(net.segment_ids[i]) for i in np.flatnonzero(shapely.intersects(net.lines, track))]
    return encode(con, near, with_successors=False)


def kubicka_track(folder: Path, work: Path) -> dict:
    """One track: online (NMEA -> matcher) vs offline HMM vs truth."""
    from pipeline.car.geometry import decode
    from pipeline.car.matcher import OnlineMatcher
    from pipeline.car.streams import StreamStats, nmea_lines, read_fixes
    from pipeline.db import connect
    from pipeline.match.evaluate import score_trip
    from pipeline.match.matcher import HmmMatcher

    tr = load_track(folder, work / folder.name)
    con = connect(work / folder.name / "kerb.duckdb", read_only=True)
    try:
        section = corridor_geometry(con, tr.net, tr.lon, tr.lat)
    finally:
        con.close()
    geo = decode(section)
    t0 = float(tr.t[0])
    base = 1_700_000_000.0  # the tracks' clocks start at 0; NMEA needs a date
    nmea = "".join(nmea_lines((base + float(t) - t0, float(la), float(lo), None)
                              for t, la, lo in zip(tr.t, tr.lat, tr.lon)))
    stats = StreamStats()
    m = OnlineMatcher(geo)
    heads, lags, lat_us = [], {}, []
    w0 = time.perf_counter()
    for fx in read_fixes(io.StringIO(nmea), stats):  # parse + match: what the car does per fix
        a = time.perf_counter()
        st = m.step(fx.t, *geo.to_local(fx.lat, fx.lon))
        lat_us.append((time.perf_counter() - a) * 1e6)
        heads.append(geo.ids[st.segment] if st.segment is not None else None)
        if st.lagged is not None:
            lags[st.lagged_seq] = geo.ids[st.lagged]
    wall = time.perf_counter() - w0
    # Memory of the stream itself (tracemalloc slows Python down: a second pass, not timed).
    m2 = OnlineMatcher(geo)
    tracemalloc.start()
    for fx in read_fixes(io.StringIO(nmea)):
        m2.step(fx.t, *geo.to_local(fx.lat, fx.lon))
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    # Offline: kerb's HMM on the whole track; the segment of each fix from its row's time span.
    off = HmmMatcher(tr.net).match("kubicka", folder.name, tr.t, tr.lon, tr.lat)
    rows = sorted(off.rows, key=lambda r: r[2])
    offline = []
    for t in tr.t:
        hit = [r[1] for r in rows if r[2] - 1e-6 <= t <= r[3] + 1e-6]
        offline.append(str(tr.net.segment_ids[hit[-1]]) if hit else None)
    seq = [m_ for m_ in range(len(heads))]
    matched_seq = [i for i, h in enumerate(heads) if h is not None]
    # The lagged path is indexed by the matcher's own fix counter (fixes it matched).
    lagged = [None] * len(heads)
    for k, i in enumerate(matched_seq):
        lagged[i] = lags.get(k, heads[i])
    both = [i for i in seq if offline[i] is not None]
    agree_head = sum(heads[i] == offline[i] for i in both) / max(len(both), 1)
    agree_lag = sum(lagged[i] == offline[i] for i in both) / max(len(both), 1)
    lengths = {str(s): float(v) for s, v in zip(tr.net.segment_ids, tr.net.length)}
    truth = [str(tr.net.segment_ids[i]) for i in tr.truth]
    s_head = score_trip([h for h in heads if h], truth, lengths, None, tr.truth_fraction)
    s_lag = score_trip([h for h in lagged if h], truth, lengths, None, tr.truth_fraction)
    s_off = score_trip([str(tr.net.segment_ids[r[1]]) for r in off.rows], truth, lengths,
                       [r[5] for r in off.rows], tr.truth_fraction)
    return {"track": folder.name, "fixes": len(heads), "geometry_segments": len(geo),
            "geometry_bytes": len(section), "located": len(matched_seq) / max(len(heads), 1),
            "agree_head": agree_head, "agree_lag": agree_lag,
            "precision_head": s_head["precision"], "recall_head": s_head["recall"],
            "precision_lag": s_lag["precision"], "recall_lag": s_lag["recall"],
            "precision_offline": s_off["precision"], "recall_offline": s_off["recall"],
            "fixes_per_s": len(heads) / wall, "latency_us_median": _pct(lat_us, 50), "latency_us_p99": _pct(lat_us, 99),
            "peak_traced_kb": peak / 1024, "nmea_skipped": stats.skipped}
