"""Car runtime benchmark (``python -m bench car``): online matching, latency, throughput, memory,
decisions vs validation's shipped rule, export geometry size.

1. Kubicka (``../shared/data/kubicka``): each real track replayed as NMEA 0183 sentences through
   the runtime's reader and online matcher on the geometry section of its network's segments
   near the track (within ``CORRIDOR_M``; the car only ever has a corridor). Per fix, the online
   segment (the filter's head, answered at once, and the fixed-lag smoothed one) against kerb's
   offline HMM (``pipeline.match``) on the same track; by length, the online path against the
   hand-checked truth (precision, recall, :func:`pipeline.match.evaluate.score_trip`).
2. Dublin (``../shared/data/dublin``): a driver simulated in SUMO (GPS CSV + candump with kerb's
   DBC); the export (h-13a's trie policy, signed) is planned from the training trips, and each
   held-out trip's own GPS and CAN streams go through the whole runtime. Against validation's
   ``shipped`` rule — the same file through :meth:`pipeline.vehicle.VehicleSchedule.decide` at
   every true segment entry, with the true prefix and the true energy left — the share of
   segments whose x agrees. Closed loop: the battery follows the runtime's own modes (the
   segment's true EV energy drawn while it says ``ev``): trips over budget. Latency fix ->
   decision (median, p99), throughput (fixes/s on one core, CSV + CAN parsing included), peak
   traced memory.
3. The geometry section's bytes for 100 stored routes on Dublin.

Results go to ``bench/out/bench_car.json``. ``KERB_BENCH_CAR_TRACKS`` limits the Kubicka tracks,
``KERB_BENCH_CAR_TRIPS`` the held-out Dublin trips (default 12).
"""

from __future__ import annotations

import io
import json
import os
import shutil
import statistics
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pandas as pd

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
OUT = HERE / "out"
WORK = OUT / "car"
SHARED = REPO.parent / "shared"
KUBICKA = SHARED / "data" / "kubicka"
DUBLIN = SHARED / "data" / "dublin" / "dublin.osm.pbf"
#: The car's geometry around a Kubicka track (m).
CORRIDOR_M = 400.0
BUDGET = 0.22


def _pct(v, q):
    return float(np.percentile(np.asarray(v, float), q)) if len(v) else float("nan")


# -- 1. Kubicka -------------------------------------------------------------------------------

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
    from bench.kubicka import load_track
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


def kubicka(n_tracks: int | None = None) -> dict | None:
    from bench.kubicka import track_dirs

    if not KUBICKA.exists():
        print(f"kubicka: skipped ({KUBICKA} absent)")
        return None
    dirs = track_dirs(KUBICKA)[:n_tracks]
    rows = []
    for d in dirs:
        r = kubicka_track(d, WORK / "kubicka")
        rows.append(r)
        print(f"  {r['track']}: {r['fixes']:5d} fixes, agree head {r['agree_head']:.3f} lag {r['agree_lag']:.3f}; "
              f"P/R lag {r['precision_lag']:.3f}/{r['recall_lag']:.3f} (offline {r['precision_offline']:.3f}/"
              f"{r['recall_offline']:.3f}); {r['fixes_per_s']:.0f} fixes/s, p99 {r['latency_us_p99']:.0f} us",
              flush=True)
    fixes = sum(r["fixes"] for r in rows)
    w = lambda k: sum(r[k] * r["fixes"] for r in rows) / fixes  # noqa: E731 - fix-weighted mean
    summary = {"tracks": len(rows), "fixes": fixes, "agree_head": w("agree_head"), "agree_lag": w("agree_lag"),
               "precision_lag_median": statistics.median(r["precision_lag"] for r in rows),
               "recall_lag_median": statistics.median(r["recall_lag"] for r in rows),
               "precision_head_median": statistics.median(r["precision_head"] for r in rows),
               "recall_head_median": statistics.median(r["recall_head"] for r in rows),
               "precision_offline_median": statistics.median(r["precision_offline"] for r in rows),
               "recall_offline_median": statistics.median(r["recall_offline"] for r in rows),
               "fixes_per_s_min": min(r["fixes_per_s"] for r in rows),
               "latency_us_p99_max": max(r["latency_us_p99"] for r in rows)}
    print(f"kubicka {len(rows)} tracks, {fixes} fixes: online = offline on {summary['agree_head']:.3f} of fixes "
          f"(head, no wait) / {summary['agree_lag']:.3f} (lag 5 fixes); median P/R vs truth "
          f"{summary['precision_lag_median']:.3f}/{summary['recall_lag_median']:.3f} (offline "
          f"{summary['precision_offline_median']:.3f}/{summary['recall_offline_median']:.3f}); slowest track "
          f"{summary['fixes_per_s_min']:.0f} fixes/s (goal >= 1000)")
    return {"summary": summary, "tracks": rows}
