"""Route fidelity of the validation replay (issue #13): does the replay drive the trip the driver drove?

For each cached Dublin validation history (``bench/out/val_dublin_core_seed<S>_t<N>.duckdb``,
built by ``python -m bench validate``) and its held-out trips as ``kerb validate`` splits them:

* matched segments against the segments the replay's SUMO route passes
  (:func:`pipeline.network.sumo_route.segments_on_route`), for the plain chaining of mapped edges
  with shortest-path gap fills from the start of the first edge to the end of the last (the
  route before this issue, ``drop_penalty=inf``) and for the route the replay drives now
  (:func:`pipeline.network.sumo_route.route_for_segments`): extra and missing segments, gap
  fills by kind, pieces left out;
* the matched segments without any SUMO edge, and why: both their end nodes are in one
  junction netconvert joined (``--junctions.join``: the segment lies inside the junction, the
  car drives it on internal lanes) or not (nodes netconvert merged into a cluster whose id it
  truncated, ``..._#3more``, or removed), and whether their OSM way has any SUMO edge;
* where the simulator's truth of the history is at hand (``<history>.work/sim/truth``, left by
  :mod:`bench.validate_setup`, or rebuilt with the same seeded ``kerb simulate drives`` call):
  matched against simulated segments (the matcher's detours and holes) and the replay's SUMO
  edges against the route the simulated driver drove, before and after.

``python -m bench route``; figures also in ``bench/out/bench_route.json``.
"""

from __future__ import annotations

import json
from pathlib import Path

HERE = Path(__file__).resolve().parent


def _truth(db: Path):
    """(trips, segments, routes) of the simulator's truth beside ``db``, or None."""
    import pandas as pd

    d = db.with_suffix(".work") / "sim" / "truth"
    if not (d / "trips.parquet").exists():
        return None
    return (pd.read_parquet(d / "trips.parquet"), pd.read_parquet(d / "segments.parquet"),
            {int(r.route_k): list(r.edges) for r in pd.read_parquet(d / "routes.parquet").itertuples()})


def _why_unmapped(segment_id: str, way_on_sumo: set, cluster: dict) -> str:
    """Why a segment (``way:u-v:k``) has no SUMO edge (see the module docstring)."""
    try:
        u, v = segment_id.split(":")[1].split("-")
    except (IndexError, ValueError):
        return "unparsed id"
    inside = cluster.get(u) is not None and cluster.get(u) == cluster.get(v)
    where = "inside one joined junction" if inside else "ends not in one named junction"
    return f"{where}, way {'has' if way_on_sumo else 'has no'} SUMO edge"


def fidelity(db: Path, held: int) -> dict:
    """The figures of one history (see the module docstring)."""
    import numpy as np
    import pandas as pd

    from pipeline.db import connect
    from pipeline.network.sumo_build import sumo_edge_table
    from pipeline.network.sumo_lookup import SumoPositionMapper, load_sumo_net
    from pipeline.network.sumo_route import end_fractions, route_for_segments, segments_on_route
    from pipeline.plan.knowledge import whole_trips
    from pipeline.validate import data as vdata

    con = connect(db, read_only=True)
    try:
        v = vdata.pick_vehicle(con, None)
        _, pieces = vdata.split_trips(con, v, held)
        net, mapper = load_sumo_net(con), SumoPositionMapper(con)
        lengths = dict(con.execute("SELECT segment_id, length_m FROM segments").fetchall())
        ways = {r[0]: set(r[1]) for r in con.execute("SELECT segment_id, osm_way_ids FROM segments").fetchall()}
        sumo_ways = set().union(*sumo_edge_table(net)["way_ids"])
        cluster = {}  # OSM node -> the SUMO junction holding it (joined junctions list their nodes)
        for n in net.getNodes():
            nid = n.getID()
            for x in (nid[len("cluster_"):].split("_") if nid.startswith("cluster_") else [nid]):
                cluster[x] = nid
        truth = _truth(db)
        out = {"history": db.name, "held_out_trips": 0, "matched_segments": 0, "unmapped": {}, "before": {},
               "after": {}}
        for k in ("before", "after"):
            out[k] = {"driven_segments": 0, "extra": 0, "extra_m": 0.0, "missing": 0, "trips_exact": 0,
                      "fills": {}, "fill_m": 0.0, "dropped_pieces": 0}
        if truth is not None:
            out["truth"] = {"habitual_trips": 0, "matched_extra": 0, "matched_extra_m": 0.0, "matched_missing": 0,
                            "matched_missing_m": 0.0, "edges_equal_before": 0, "edges_equal_after": 0,
                            "detours": {}, "holes": {}}
            starts = truth[0]["t_start"].map(lambda x: x.timestamp()).to_numpy()
        unmapped: dict[str, str] = {}
        for trip in whole_trips(pieces):
            segs = trip.segments
            out["held_out_trips"] += 1
            out["matched_segments"] += len(segs)
            routes = {"before": route_for_segments(con, segs, net=net, drop_penalty=float("inf")),
                      "after": route_for_segments(con, segs, *end_fractions(con, trip.trip_id, segs), net=net)}
            for s in routes["after"].unmapped:
                unmapped[s] = _why_unmapped(s, ways.get(s, set()) & sumo_ways, cluster)
            want = [s for s in segs if s in mapper._by_segment]
            for k, r in routes.items():
                got = segments_on_route(mapper, r.edges, None if k == "before" else r.depart_pos,
                                        None if k == "before" else r.arrival_pos, sliver_m=0.0)
                extra = [s for s in got if s not in set(segs)]
                o = out[k]
                o["driven_segments"] += len(got)
                o["extra"] += len(extra)
                o["extra_m"] += sum(lengths.get(s, 0.0) for s in extra)
                o["missing"] += sum(1 for s in want if s not in set(got))
                o["trips_exact"] += int(not extra and all(s in set(got) for s in want))
                o["dropped_pieces"] += len(r.dropped)
                for f in r.fills:
                    o["fills"][f.kind] = o["fills"].get(f.kind, 0) + 1
                    o["fill_m"] += f.length_m
            if truth is not None:
                tt, ts, rk_edges = truth
                i = int(np.argmin(np.abs(starts - pd.Timestamp(trip.t_start).timestamp())))
                seg = ts[(ts.trip_id == tt.trip_id.iloc[i]) & ts.segment_id.notna()]
                true = set(seg.segment_id)
                seen = set(seg[seg.observed_fraction > 0].segment_id)
                t = out["truth"]
                det = [s for s in segs if s not in true]
                t["matched_extra"] += len(det)
                t["matched_extra_m"] += sum(lengths.get(s, 0.0) for s in det)
                for s in det:
                    t["detours"][s] = t["detours"].get(s, 0) + 1
                hole = [s for s in seen if s not in set(segs)]
                t["matched_missing"] += len(hole)
                for s in hole:
                    t["holes"][s] = t["holes"].get(s, 0) + 1
                t["matched_missing_m"] += sum(lengths.get(s, 0.0) for s in hole)
                rk = int(tt.route_k.iloc[i])
                if rk in rk_edges:  # habitual: the driven SUMO route is stored
                    t["habitual_trips"] += 1
                    t["edges_equal_before"] += int(routes["before"].edges == rk_edges[rk])
                    t["edges_equal_after"] += int(routes["after"].edges == rk_edges[rk])
        for k in ("before", "after"):
            out[k]["extra_m"], out[k]["fill_m"] = round(out[k]["extra_m"], 1), round(out[k]["fill_m"], 1)
        if truth is not None:
            for key in ("matched_extra_m", "matched_missing_m"):
                out["truth"][key] = round(out["truth"][key], 1)
        reasons: dict[str, int] = {}
        for r in unmapped.values():
            reasons[r] = reasons.get(r, 0) + 1
        n_unmapped = sum(1 for p in whole_trips(pieces) for s in p.segments if s in unmapped)
        out["unmapped"] = {"distinct": len(unmapped), "traversals": n_unmapped, "reasons": reasons,
                           "length_m": round(sum(lengths.get(s, 0.0) for s in unmapped), 1),
                           "segments": sorted(unmapped)}
        out["network"] = {"segments": len(lengths),
                          "without_sumo_edge": con.execute("SELECT count(*) FROM segments WHERE segment_id NOT IN "
                                                           "(SELECT segment_id FROM segment_sumo)").fetchone()[0]}
    finally:
        con.close()
    return out


def main() -> None:
    from bench import validate_setup as vs

    res = {}
    for name, (seed, trips, _days, held) in (("headline", vs.HEADLINE), ("second", vs.SECOND)):
        db = vs.history_path(seed, trips)
        if not db.exists():
            print(f"({db}: not built; `python -m bench validate` builds it)")
            continue
        res[name] = fidelity(db, held)
        print(name, json.dumps(res[name], indent=1))
    (HERE / "out").mkdir(exist_ok=True)
    (HERE / "out" / "bench_route.json").write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
