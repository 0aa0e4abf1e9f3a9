"""Pedestrians: SUMO persons walking the network for a day, counted per edge and hour.

Walkers start on pedestrian-allowed edges drawn with per-edge weights (given, or random
log-normal "hotspots") and walk to an edge 200-1200 m away; departures follow a city-centre
diurnal profile. SUMO (the ``sumo`` program, so the process's libsumo slot stays free) routes
them on sidewalks and crossings and writes ``edgeData`` with ``detectPersons="walk"`` per hour.
kerb rewrites that file without SUMO's dated header, with the counts multiplied by per-edge
scale factors when given (e.g. derived from real footfall counters), and also as a plain
``sumo_edge_id,hour,persons`` CSV.
"""

from __future__ import annotations

import math
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.errors import KerbError
from pipeline.ingest.density import footfall
from pipeline.ingest.density.edgedata import edge_counts_per_hour, read_edgedata
from pipeline.sumo import SumoOptions, run_sumo, write_edgedata_additional

#: Share of a day's walkers departing in each hour (city centre: lunch and evening peaks).
DIURNAL = np.array([0.5, 0.3, 0.2, 0.2, 0.3, 0.8, 2.0, 4.5, 6.5, 5.5, 5.5, 6.5,
                    8.0, 8.0, 6.5, 6.5, 7.5, 8.5, 6.0, 4.5, 3.5, 2.5, 1.5, 1.0])
DIURNAL = DIURNAL / DIURNAL.sum()

#: Attributes of a SUMO edgeData ``<edge>`` that count persons (scaled with them).
_COUNT_ATTRS = ("sampledSeconds", "entered", "left", "departed", "arrived", "laneChangedFrom", "laneChangedTo")


def _walk_edges(net_path: Path) -> tuple[list[str], np.ndarray]:
    # sumolib: start-up time; only the SUMO steps read nets with it
    import sumolib

    net = sumolib.net.readNet(str(net_path), withInternal=False)
    ids, xy = [], []
    for e in net.getEdges():
        if e.allows("pedestrian") and e.getLength() >= 5.0 and e.getFunction() == "":
            (x0, y0), (x1, y1) = e.getShape()[0], e.getShape()[-1]
            ids.append(e.getID())
            xy.append(((x0 + x1) / 2, (y0 + y1) / 2))
    return ids, np.array(xy, dtype=float).reshape(-1, 2)


def write_person_trips(path: Path, edges: list[str], xy: np.ndarray, n_persons: int, rng: np.random.Generator,
                       weights: np.ndarray | None = None, dist_m: tuple[float, float] = (200.0, 1200.0)) -> int:
    """Write a SUMO route file of ``n_persons`` walking ``personTrip`` s over one day."""
    # scipy: start-up time; only this computation needs it
    from scipy.spatial import cKDTree

    w = weights if weights is not None else rng.lognormal(0.0, 1.0, len(edges))
    w = w / w.sum()
    tree = cKDTree(xy)
    hours = rng.choice(24, size=n_persons, p=DIURNAL)
    departs = np.sort(hours * 3600.0 + rng.uniform(0, 3600.0, n_persons))
    lines = ['<routes>']
    n = 0
    for i, dep in enumerate(departs):
        a = int(rng.choice(len(edges), p=w))
        near = tree.query_ball_point(xy[a], dist_m[1])
        far = [j for j in near if np.hypot(*(xy[j] - xy[a])) >= dist_m[0]]
        if not far:
            continue
        b = far[int(rng.integers(len(far)))]
        lines.append(f'    <person id="p{i}" depart="{dep:.1f}"><personTrip from="{edges[a]}" to="{edges[b]}"/></person>')
        n += 1
    lines.append("</routes>")
    path.write_text("\n".join(lines) + "\n")
    return n


def write_scaled_edgedata(src: Path, dst: Path, scale: dict[str, float] | float = 1.0, default: float = 1.0) -> None:
    """Copy an edgeData file without SUMO's dated header, multiplying person counts by ``scale``
    (one factor, or per edge id; edges not in the dict get ``default``)."""
    tree = ET.parse(str(src))
    for ed in tree.getroot().iter("edge"):
        f = scale if isinstance(scale, (int, float)) else scale.get(ed.get("id"), default)
        if f != 1.0:
            for a in _COUNT_ATTRS:
                if ed.get(a) is not None:
                    ed.set(a, f"{float(ed.get(a)) * f:.2f}")
    ET.indent(tree)
    tree.write(str(dst), encoding="unicode", xml_declaration=False)
    with open(dst, "a") as fh:
        fh.write("\n")


def footfall_scale(net_path: Path, edgedata: Path, footfall_csv: Path, locations_csv: Path,
                   radius_m: float = 40.0) -> tuple[float, dict]:
    """Factor turning simulated walkers into the real counts of footfall counters.

    For each counter with a location (the Dublin City Council layout, read with
    :mod:`pipeline.ingest.density.footfall`), the simulated walkers per hour on the walkable edges within
    ``radius_m`` (both sidewalks of a street) are compared with the counter's mean hourly count;
    the factor is the median of real / simulated over the counters with simulated walkers.

    Returns
    -------
    factor : float
    facts : dict
        Per-counter real and simulated means, counters used, counters without walkers nearby.
    """
    # sumolib: start-up time; only the SUMO steps read nets with it
    import sumolib

    wide, _ = footfall.read_footfall(footfall_csv)
    locs, _ = footfall.read_locations(locations_csv)
    pairs, _, _ = footfall.match_counters(list(wide.columns), list(locs["name"]))
    day, _ = footfall.hourly_profiles(wide[list(pairs)].rename(columns=pairs))
    real = day.groupby("counter")["persons"].mean()
    sim = edge_counts_per_hour(read_edgedata(edgedata))
    # mean over all 24 hours, an hour without walkers counting as 0
    sim_mean = sim.groupby("edge_id")["per_h"].sum() / 24.0
    net = sumolib.net.readNet(str(net_path), withInternal=False)
    rows = []
    for _, loc in locs[locs["name"].isin(real.index)].iterrows():
        x, y = net.convertLonLat2XY(loc["lon"], loc["lat"])
        near = [e.getID() for e, _d in net.getNeighboringEdges(x, y, radius_m) if e.allows("pedestrian")]
        rows.append({"counter": loc["name"], "real_per_h": float(real[loc["name"]]),
                     "sim_per_h": float(sim_mean.reindex(near).fillna(0.0).sum()), "edges": len(near)})
    facts = pd.DataFrame(rows, columns=["counter", "real_per_h", "sim_per_h", "edges"])
    ok = facts[facts["sim_per_h"] > 0]
    if ok.empty:
        raise KerbError(f"{locations_csv}: no footfall counter lies within {radius_m:g} m of simulated walkers "
                        "(is the counter file for this city? raise --persons-per-day)")
    factor = float(np.median(ok["real_per_h"] / ok["sim_per_h"]))
    return factor, {"footfall_factor": factor, "counters_used": int(len(ok)),
                    "counters_without_walkers": facts.loc[facts["sim_per_h"] <= 0, "counter"].tolist(),
                    "counters": facts.round(3).to_dict("records")}


def simulate_pedestrians(net_path: str | Path, out_dir: str | Path, *, persons_per_day: int = 3000, seed: int = 0,
                         weights: dict[str, float] | None = None, scale: dict[str, float] | float = 1.0,
                         step_length: float = 1.0, footfall: tuple[Path, Path] | None = None) -> dict:
    """Walk ``persons_per_day`` persons for 24 h and write their density per edge and hour.

    Parameters
    ----------
    net_path : path
        SUMO net (with sidewalks / footways).
    out_dir : path
        Gets ``edgedata.xml`` (SUMO edgeData, scaled) and ``density.csv``.
    persons_per_day : int
    seed : int
    weights : dict, optional
        Relative attractiveness per SUMO edge (origins are drawn by it); random hotspots if None.
    scale : float or dict
        Factor(s) turning simulated walkers into real counts (per edge id where a dict).
    footfall : (footfall_csv, locations_csv), optional
        Real counters: the counts are further multiplied by :func:`footfall_scale`.

    Returns
    -------
    dict
        ``persons``, ``edges_with_walkers``, file paths.
    """
    net_path, out_dir = Path(net_path), Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if persons_per_day < 1:
        raise KerbError(f"--persons-per-day {persons_per_day}: must be at least 1")
    rng = np.random.default_rng(seed + 104729)
    edges, xy = _walk_edges(net_path)
    if len(edges) < 2:
        raise KerbError(f"{net_path}: no edges where pedestrians may walk (build the net with sidewalks)")
    w = None
    if weights:
        w = np.array([max(0.0, float(weights.get(e, 0.0))) for e in edges]) + 1e-6
    with tempfile.TemporaryDirectory(prefix="kerb_peds_") as tmp:
        tmp = Path(tmp)
        routes = tmp / "persons.rou.xml"
        n = write_person_trips(routes, edges, xy, persons_per_day, rng, w)
        raw = tmp / "edgedata.xml"
        add = write_edgedata_additional(tmp / "edgedata.add.xml", raw, 3600.0, persons=True, data_id="pedestrians")
        opts = SumoOptions(step_length=step_length, seed=seed, emissions=False, additional=[add], routes=[routes],
                           end=24 * 3600.0, extra=["--ignore-route-errors", "true"])
        run_sumo(net_path, opts)
        dst = out_dir / "edgedata.xml"
        ff, facts = (1.0, None) if footfall is None else footfall_scale(net_path, raw, *footfall)
        if isinstance(scale, dict):
            write_scaled_edgedata(raw, dst, {e: f * ff for e, f in scale.items()}, default=ff)
        else:
            write_scaled_edgedata(raw, dst, scale * ff)
    # Read back the way `kerb ingest density` reads it (entered + departed per edge and hour).
    dens = edge_counts_per_hour(read_edgedata(dst)).rename(columns={"edge_id": "sumo_edge_id", "per_h": "persons"})
    dens = dens.sort_values(["sumo_edge_id", "hour"]).reset_index(drop=True)
    dens["persons"] = dens["persons"].round(3)
    dens.to_csv(out_dir / "density.csv", index=False, lineterminator="\n")
    return {"persons": n, "edges_with_walkers": int(dens["sumo_edge_id"].nunique()), "footfall": facts,
            "edgedata": str(dst), "density_csv": str(out_dir / "density.csv"),
            "busiest_hour": int(dens.groupby("hour")["persons"].sum().idxmax()) if len(dens) else None,
            "mean_persons_per_edge_hour": float(dens["persons"].mean()) if len(dens) else math.nan}
