"""Replay held-out trips in libsumo with pedestrians, one run per trip and strategy.

One simulation serves every run (starting SUMO on a city net costs tens of seconds): each run
inserts the car on the trip's SUMO route (its matched segments, via
:func:`pipeline.network.sumo_route_for_segments`) and drives it with the simulator's own loop
(:func:`pipeline.simulate.drive.drive_trip`) and the shared :class:`pipeline.sumo.ModeController`.

Fractions. The paper's x_s is the share of segment s driven electric. The controller switches
whole "segments" one step before they are reached, so :class:`FractionIndex` presents each
segment to it as two pieces: the *head* (the first x·L metres, electric) and the *tail*
(the rest, petrol). x is not known before the car gets there: the head spans the whole
segment until the controller asks for its mode (one step before entry), at which moment the
strategy re-plans and the split point is set. The tail (``<segment>#petrol``) is always petrol.
Driving the electric part first means the decision made at entry is acted on at once, with
the energy left known exactly.

Pedestrians. Before each run, walkers are added next to the route (origins within
``WALKER_RADIUS_M`` of it, drawn in proportion to ``pedestrian_density`` of the trip's hour on
the segments of each SUMO edge) and walk to an edge 200-1200 m away (the same rule as the
simulator's pedestrian day, :mod:`pipeline.simulate.pedestrians`); SUMO's ``edgeData`` with
``detectPersons="walk"`` per minute then says how many were on each edge when the car passed.
A trip's walks are drawn and routed once and the same walks are added before each of its
strategies (routing a walk costs ~10 ms on Dublin; it was most of the replay's time).
"""

from __future__ import annotations

import bisect
import time
from collections.abc import Callable, Collection, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.constructs.driver import PlannedTrip
from pipeline.errors import InputFileError, KerbError
from pipeline.ingest.density.edgedata import read_edgedata
from pipeline.simulate.drive import Battery, drive_trip
from pipeline.sumo import Simulation, SumoOptions, add_phev_type, write_edgedata_additional

#: Suffix of a segment's petrol tail piece.
TAIL = "#petrol"
#: Walkers start within this distance of the route (m).
WALKER_RADIUS_M = 400.0
#: Walking speed used to turn persons/hour into persons present (m/s).
WALK_SPEED_MS = 1.3
#: Period of the per-edge person counts (s).
COUNT_PERIOD_S = 60.0


def base_segment(piece: str | None) -> str | None:
    """The segment a piece belongs to."""
    if not isinstance(piece, str):  # None (an edge without segment; NaN once in a DataFrame)
        return None
    return piece[: -len(TAIL)] if piece.endswith(TAIL) else piece


class FractionIndex:
    """Segment lookup (``locate`` / ``on_edge`` like :class:`pipeline.simulate.segmap.SegmentIndex`)
    whose segments are split into an electric head of x·L metres and a petrol tail.

    Parameters
    ----------
    rows : iterable of (segment_id, sumo_edge_id, edge_start_m, edge_end_m, seg_start_m, seg_end_m)
    lengths : dict
        Segment length (m); defaults to the largest ``seg_end_m`` seen.
    """

    def __init__(self, rows, lengths: dict[str, float] | None = None):
        self._ranges: dict[str, list[tuple[float, float, str, float, float]]] = {}
        self.length: dict[str, float] = dict(lengths or {})
        for seg, edge, e0, e1, s0, s1 in rows:
            e0, e1 = float(e0), float(e1)
            s0 = 0.0 if s0 is None else float(s0)
            s1 = (s0 + e1 - e0) if s1 is None else float(s1)
            self._ranges.setdefault(str(edge), []).append((min(e0, e1), max(e0, e1), str(seg), s0, s1))
            self.length[str(seg)] = max(self.length.get(str(seg), 0.0), s1)
        for lst in self._ranges.values():
            lst.sort()
        self.fraction: dict[str, float] = {}
        #: When set and true, every piece is petrol (the budget guard: the energy is spent).
        self.exhausted: Callable[[], bool] | None = None

    @classmethod
    def from_db(cls, con) -> "FractionIndex":
        rows = con.execute(
            "SELECT m.segment_id, m.sumo_edge_id, m.edge_start_m, m.edge_end_m, m.seg_start_m, m.seg_end_m "
            "FROM segment_sumo m WHERE m.edge_start_m IS NOT NULL ORDER BY m.sumo_edge_id, m.edge_start_m").fetchall()
        lengths = dict(con.execute("SELECT segment_id, length_m FROM segments").fetchall())
        return cls(rows, lengths)

    def reset(self) -> None:
        """Forget the fractions and the guard (a new run)."""
        self.fraction.clear()
        self.exhausted = None

    def edges(self) -> list[str]:
        return list(self._ranges)

    def on_edge(self, edge: str) -> list[tuple[str, float, float]]:
        """Pieces on an edge, sorted by start (head before tail where they start together)."""
        out = []
        spent = self.exhausted is not None and self.exhausted()
        for e0, e1, seg, s0, s1 in self._ranges.get(edge, []):
            if spent:  # new piece ids, so the controller asks again (and hears "petrol")
                out.append((seg + TAIL, e0, e1))
                continue
            x = self.fraction.get(seg)
            if x is None or x >= 1.0:
                out.append((seg, e0, e1))
                continue
            split = x * self.length.get(seg, s1)
            if split > s0:
                cut = e0 + (min(split, s1) - s0) / max(s1 - s0, 1e-9) * (e1 - e0)
                out.append((seg, e0, cut))
                if split < s1:
                    out.append((seg + TAIL, cut, e1))
            else:
                out.append((seg + TAIL, e0, e1))
        return out

    def locate(self, edge: str, pos: float, next_edge: str | None = None) -> str | None:
        """The piece at a lane position (internal ``:`` edges: the start of ``next_edge``)."""
        if edge.startswith(":"):
            if next_edge is None:
                return None
            edge, pos = next_edge, 0.0
        pieces = self.on_edge(edge)
        if not pieces:
            return None
        starts = [a for _, a, _ in pieces]
        i = bisect.bisect_right(starts, pos + 1e-9) - 1
        return pieces[max(i, 0)][0]


@dataclass
class HeldOutTrip:
    """A trip to replay: its matched segments, SUMO edges and hour of day."""

    trip_id: str
    segments: list[str]
    edges: list[str]
    hour: int
    t_start: object = None
    strategies: tuple[str, ...] | None = None   # only these (default: all of the replay)


@dataclass
class Run:
    """One trip driven under one strategy."""

    trip_id: str
    strategy: str
    hour: int
    steps: pd.DataFrame
    decisions: list[dict]
    arrived: bool
    teleported: bool
    wall_s: float
    sim_s: float
    walkers: int = 0
    error: str | None = None
    guard_cut: bool = False
    guard_cut_t: float | None = None   # simulation time the guard switched to petrol


@dataclass
class Walkers:
    """Pedestrian edges of the running simulation (read through libsumo, not sumolib: a city
    net is read once, by SUMO)."""

    edges: list[str]
    xy: np.ndarray
    length: np.ndarray
    weight_of: Callable[[str, int], float]
    rng: np.random.Generator
    n_added: int = 0
    tree: object = field(default=None, repr=False)

    @classmethod
    def from_simulation(cls, weight_of, seed: int) -> "Walkers":
        # libsumo: loaded only where a simulation runs (one per process); scipy: start-up time; only this computation needs it
        import libsumo as t
        from scipy.spatial import cKDTree

        ids, xy, ln = [], [], []
        for e in t.edge.getIDList():
            if e.startswith(":"):
                continue
            lane = f"{e}_0"
            if "pedestrian" not in t.lane.getAllowed(lane) and t.lane.getAllowed(lane):
                continue
            length = t.lane.getLength(lane)
            if length < 5.0:
                continue
            shp = t.lane.getShape(lane)
            ids.append(e)
            xy.append(((shp[0][0] + shp[-1][0]) / 2, (shp[0][1] + shp[-1][1]) / 2))
            ln.append(length)
        xy = np.array(xy, float).reshape(-1, 2)
        return cls(ids, xy, np.array(ln), weight_of, np.random.default_rng(seed + 7717), tree=cKDTree(xy))

    def plan(self, route_xy: np.ndarray, hour: int, n: int,
             dist_m: tuple[float, float] = (200.0, 1200.0)) -> list[tuple[int, float, tuple]]:
        """Draw up to ``n`` walks starting near the route, weighted by the hour's density:
        (origin edge, start position, stages). Routing a walk costs ~15 ms on a city net, so a
        trip's walks are drawn and routed once and added again for each strategy (:meth:`add`)."""
        # libsumo: loaded only where a simulation runs (one per process)
        import libsumo as t

        if n <= 0 or len(self.edges) < 2:
            return []
        near = sorted(set(j for hits in self.tree.query_ball_point(route_xy, WALKER_RADIUS_M) for j in hits))
        if not near:
            return []
        w = np.array([self.weight_of(self.edges[j], hour) for j in near]) + 1e-3
        picks = self.rng.choice(near, size=n, p=w / w.sum())
        out = []
        for a in picks:
            cand = np.asarray(self.tree.query_ball_point(self.xy[a], dist_m[1]), dtype=np.int64)
            if len(cand):
                cand = cand[np.hypot(*(self.xy[cand] - self.xy[a]).T) >= dist_m[0]]
            if not len(cand):
                continue
            b = int(cand[int(self.rng.integers(len(cand)))])
            stages = t.simulation.findIntermodalRoute(self.edges[a], self.edges[b], modes="", pType="DEFAULT_PEDTYPE")
            if not stages:
                continue
            out.append((int(a), float(self.rng.uniform(0.0, self.length[a])), tuple(stages)))
        return out

    def add(self, walks: Sequence[tuple[int, float, tuple]]) -> int:
        """Put the planned walks into the simulation now (new person ids each time)."""
        # libsumo: loaded only where a simulation runs (one per process)
        import libsumo as t

        for a, pos, stages in walks:
            pid = f"w{self.n_added}"
            t.person.add(pid, self.edges[a], pos, depart=-3)  # -3: depart now
            for st in stages:
                t.person.appendStage(pid, st)
            self.n_added += 1
        return len(walks)

    def spawn(self, route_xy: np.ndarray, hour: int, n: int, dist_m: tuple[float, float] = (200.0, 1200.0)) -> int:
        """Draw, route and add up to ``n`` walkers at once."""
        return self.add(self.plan(route_xy, hour, n, dist_m))


def walkers_for_route(trip: HeldOutTrip, density_of: Callable[[str, int], float], lengths: dict[str, float],
                      scale: float, cap: int) -> int:
    """Walkers to add for a run: the persons present on the route's segments at the trip's hour
    (persons/hour × L / walking speed), times ``scale``, within [5, cap]."""
    present = sum(density_of(s, trip.hour) * lengths.get(s, 50.0) / (WALK_SPEED_MS * 3600.0) for s in trip.segments)
    return int(min(cap, max(5, round(scale * present))))


def replay_runs(net: Path, trips: Sequence[HeldOutTrip], strategies: Sequence[str], index: FractionIndex,
                decide: Callable, *, budget_kwh: float, seed: int, work_dir: Path,
                density_of: Callable[[str, int], float], walker_weight: Callable[[str, int], float],
                walker_scale: float = 1.0, walker_cap: int = 150, capacity_kwh: float = 4.4,
                guard: bool | Collection[str] = False,
                progress: Callable | None = None,
                on_run: Callable[[Run], None] | None = None) -> tuple[list[Run], pd.DataFrame, dict]:
    """Drive every (trip, strategy) in one libsumo simulation.

    Parameters
    ----------
    decide : callable
        ``(strategy, trip, segment, prefix, energy_left_kwh) -> x`` (the online planner).
    guard : bool or collection of str
        Budget guard (for every strategy, or for the strategies named): once the energy used
        plus the largest step's so far would reach the budget, the
        rest of the trip is petrol whatever the plan says (a car in charge-sustaining mode).
    density_of : callable
        ``(segment, hour) -> persons/hour`` (for the number of walkers).
    walker_weight : callable
        ``(sumo_edge, hour) -> weight`` of a walker starting there.
    on_run : callable, optional
        Called with every finished :class:`Run` before the next one starts (a later run of
        the same trip may depend on it: the hindsight bound's replay).

    Returns
    -------
    runs : list of Run
    persons : DataFrame
        ``sumo_edge_id, minute, persons_present`` from SUMO's per-minute edgeData.
    facts : dict
        simulation start-up time, signals switched off, walkers added.
    """
    work_dir.mkdir(parents=True, exist_ok=True)
    counts = work_dir / "persons_edgedata.xml"
    add = write_edgedata_additional(work_dir / "persons.add.xml", counts, COUNT_PERIOD_S, persons=True,
                                    data_id="validate_persons")
    opts = SumoOptions(seed=seed, additional=[add], extra=["--ignore-route-errors", "true"])
    runs: list[Run] = []
    t0 = time.perf_counter()
    sim = Simulation(net, opts).start()
    facts = {"sumo_start_s": round(time.perf_counter() - t0, 2), "signals_switched_off": len(sim.signals_off)}
    try:
        # libsumo: loaded only where a simulation runs (one per process)
        import libsumo as t

        vtype = add_phev_type()
        walkers = Walkers.from_simulation(walker_weight, seed)
        routing = 0.0
        for trip in trips:
            # The same walks (origins, destinations, routes) for every strategy of the trip.
            r0 = time.perf_counter()
            walks = walkers.plan(_route_xy(trip.edges), trip.hour,
                                 walkers_for_route(trip, density_of, index.length, walker_scale, walker_cap))
            routing += time.perf_counter() - r0
            for name in (trip.strategies or strategies):
                n_w = walkers.add(walks)
                for _ in range(30):  # let the new walkers spread out before the car comes
                    sim.step()
                guarded = guard if isinstance(guard, bool) else name in guard
                runs.append(_one_run(sim, t, trip, name, index, decide, budget_kwh, capacity_kwh, vtype, n_w, guarded))
                if on_run is not None:
                    on_run(runs[-1])
                if progress is not None:
                    progress()
        facts["walkers_added"] = walkers.n_added
        facts["walker_routing_s"] = round(routing, 2)
        facts["walk_edges"] = len(walkers.edges)
    finally:
        sim.close()
    try:
        persons = read_edgedata(counts)
    except InputFileError:  # no walker was ever on an edge
        return runs, pd.DataFrame(columns=["sumo_edge_id", "minute", "persons_present"]), facts
    persons = pd.DataFrame({"sumo_edge_id": persons["edge_id"],
                            "minute": (persons["begin_s"] // COUNT_PERIOD_S).astype("int64"),
                            "persons_present": persons["sampled_s"] / COUNT_PERIOD_S})
    return runs, persons, facts


def _route_xy(edges: Sequence[str]) -> np.ndarray:
    # libsumo: loaded only where a simulation runs (one per process)
    import libsumo as t

    pts = []
    for e in edges:
        shp = t.lane.getShape(f"{e}_0")
        pts.extend(shp[:: max(1, len(shp) // 4)])
    return np.array(pts, float).reshape(-1, 2)


def _one_run(sim, t, trip: HeldOutTrip, name: str, index: FractionIndex, decide, budget_kwh: float,
             capacity_kwh: float, vtype: str, n_walkers: int, guard: bool = False) -> Run:
    index.reset()
    # Start at half charge so that SUMO's regeneration is never clipped at a full battery.
    battery = Battery(capacity_kwh=capacity_kwh, soc=0.5, reserve=-1.0)
    decisions: list[dict] = []
    prefix: list[str] = []

    def used_kwh() -> float:
        return (0.5 - battery.soc) * capacity_kwh

    def zone(piece: str) -> bool:
        if piece.endswith(TAIL):
            return False
        if not prefix or prefix[-1] != piece:
            prefix.append(piece)
        left = budget_kwh - used_kwh()
        x = float(decide(name, trip, piece, list(prefix), left))
        x = min(max(x, 0.0), 1.0)
        if x * index.length.get(piece, 100.0) < 0.5:  # under half a metre: not worth a switch
            x = 0.0
        index.fraction[piece] = x
        decisions.append({"segment_id": piece, "seq": len(decisions), "x": x, "energy_left_kwh": left,
                          "t": sim.time})
        return x > 0

    cut = {"at": None, "t": None, "used": 0.0, "step": 0.0}

    def exhausted() -> bool:
        if cut["at"] is not None:
            return True
        now, used = sim.time, used_kwh()
        if now != cut["t"]:  # once per step: the largest step's energy of the run so far (the next
            # step may cost more than the last one: a start from a light after idling)
            cut["step"], cut["used"], cut["t"] = max(cut["step"], used - cut["used"]), used, now
        if used + cut["step"] >= budget_kwh:
            cut["at"] = now
            return True
        return False

    planned = PlannedTrip(trip_id=f"{trip.trip_id}|{name}", route_k=0, edges=tuple(trip.edges),
                          depart_unix=sim.time, ev_trip=False, charged_before=False)
    w0, s0 = time.perf_counter(), sim.time
    if guard:
        index.exhausted = exhausted
    try:
        d = drive_trip(sim, planned, sim.time, index, battery, zone, vtype, None, max_s=3 * 3600.0)
    except KerbError as e:
        return Run(trip.trip_id, name, trip.hour, pd.DataFrame(), decisions, False, False,
                   time.perf_counter() - w0, 0.0, n_walkers, str(e))
    index.exhausted = None
    return Run(trip.trip_id, name, trip.hour, d.steps, decisions, d.arrived, d.teleported,
               time.perf_counter() - w0, sim.time - s0, n_walkers, guard_cut=cut["at"] is not None,
               guard_cut_t=cut["at"])
