"""Replay held-out trips in libsumo with pedestrians, one run per trip and strategy.

One simulation serves every run (starting SUMO on a city net costs tens of seconds): each run
inserts the car on the trip's SUMO route (its own matched segments, from where the first was
entered to where the last was left, :func:`pipeline.network.sumo_route.route_for_segments`) and drives it with the simulator's own loop
(:func:`pipeline.simulate.drive.drive_trip`) and the shared :class:`pipeline.sumo.ModeController`.

Fractions. The paper's x_s is the share of segment s driven electric. The controller switches
whole "segments" one step before they are reached, so :class:`pipeline.validate.pieces.FractionIndex` presents each
segment to it as two pieces: the *head* (the first x·L metres, electric) and the *tail*
(the rest, petrol). x is not known before the car gets there: the head spans the whole
segment until the controller asks for its mode (one step before entry), at which moment the
strategy re-plans and the split point is set. The tail (``<segment>#petrol``) is always petrol.
Driving the electric part first means the decision made at entry is acted on at once, with
the energy left known exactly. A run given a minimum electric speed (the shipped file's
``ev_min_speed_ms``, :func:`pipeline.vehicle.electric_now`) drives its heads petrol while the
car, at its speed of the last step, stands or creeps: the controller is asked about the step to
come after every step, and the head is then presented as the tail.

Pedestrians. Before each trip, walkers are added next to the route (origins within
``WALKER_RADIUS_M`` of it, drawn in proportion to ``pedestrian_density`` of the trip's hour on
the segments of each SUMO edge) and walk to an edge 200-1200 m away (the same rule as the
simulator's pedestrian day, :mod:`pipeline.simulate.pedestrians`). Every step, the walkers on
the car's edge are counted through libsumo (``persons_present`` of the run's steps): a run
counts the persons *it* meets, nobody else's.

Fair runs. Every strategy of a trip meets identical conditions. Before each run the previous
run's walkers are removed, every signal is put back to its program, phase and time left as at
the start of the simulation, the trip's walks are added again (the same origins, positions and
routes, drawn once per trip from the trip's own seed) and walk ``SETTLE_STEPS`` s; then the car
departs, on the run's own clock (``t`` = ``SETTLE_STEPS`` at departure in every run). So the
runs of a trip do not depend on which trips or strategies came before them. The simulation time
itself only moves on: rewinding it with ``simulation.loadState`` was tried and rejected — SUMO
1.28 keeps per-lane caches stamped with the time of the run before (the same strategy loaded
twice drove differently from the fourth step on, alternating between two trajectories), and
loading does not restore its random number generators. Nothing random is left to the driver:
no dawdling (``sigma`` 0, also at minor links), no speed-gain or keep-right lane changes, a
speed factor drawn per trip from the seed (SUMO's default N(1, 0.1) clipped to [0.2, 2]), every
walker at the pedestrian type's mean pace. The emission class does not change SUMO's motion,
so all runs of a trip drive the same trajectory (tested) and differ only in mode, energy and
exhaust.
"""

from __future__ import annotations

import time
import zlib
from collections.abc import Callable, Collection, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.constructs.driver import PlannedTrip
from pipeline.errors import KerbError
from pipeline.network.sumo_route import summarise_routes
from pipeline.simulate.drive import Battery, drive_trip
from pipeline.sumo import Simulation, SumoOptions, add_phev_type
from pipeline.sumo.phev import PHEV_EV_CLASS, PHEV_ICE_CLASS
from pipeline.validate.walkers import Walkers, route_xy, walkers_for_route
from pipeline.validate.pieces import TAIL, FractionIndex

#: Steps the trip's walkers walk before the car departs (they spread out from their origins).
SETTLE_STEPS = 30


@dataclass
class HeldOutTrip:
    """A trip to replay: its matched segments, SUMO edges and hour of day."""

    trip_id: str
    segments: list[str]
    edges: list[str]
    hour: int
    t_start: object = None
    strategies: tuple[str, ...] | None = None   # only these (default: all of the replay)
    depart_pos: float | None = None   # lane metres on edges[0] / edges[-1] where it starts / ends
    arrival_pos: float | None = None  # (None: the edge's start / end)
    route: object = None   # how the edges were built (pipeline.network.sumo_route.SegmentRoute)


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


def replay_runs(net: Path, trips: Sequence[HeldOutTrip], strategies: Sequence[str], index: FractionIndex,
                decide: Callable, *, budget_kwh: float, seed: int, work_dir: Path,
                density_of: Callable[[str, int], float], walker_weight: Callable[[str, int], float],
                walker_scale: float = 1.0, walker_cap: int = 150, capacity_kwh: float = 4.4,
                guard: bool | Collection[str] = False,
                progress: Callable | None = None,
                on_run: Callable[[Run], None] | None = None,
                schedule: Callable[[str, HeldOutTrip], Collection[float] | None] | None = None,
                min_speed: dict[str, float] | None = None,
                ) -> tuple[list[Run], pd.DataFrame, dict]:
    """Drive every (trip, strategy) in one libsumo simulation, every run of a trip from the
    same saved state (see the module docstring).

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
    schedule : callable, optional
        ``(strategy, trip) -> steps or None``: a run given steps (run clock ``t`` of the
        steps to drive electric) is driven step by step instead of by segment fractions (the
        hindsight bound's replay: every run of a trip drives the same trajectory).
    min_speed : dict, optional
        Strategy -> minimum electric speed (m/s): that strategy's heads are petrol while the car
        is slower (the shipped file's rule, :func:`pipeline.vehicle.electric_now`).

    Returns
    -------
    runs : list of Run
        Each run's steps carry ``persons_present``: walkers on the car's edge at that step.
    persons : DataFrame
        ``trip_id, strategy, t, sumo_edge_id, persons_present``: those counts, one row per step.
    facts : dict
        SUMO start-up time, signals switched off, walkers added, ``routes`` (how they were built).
    """
    work_dir.mkdir(parents=True, exist_ok=True)
    opts = SumoOptions(seed=seed, additional=[_deterministic_car(work_dir / "car.add.xml")],
                       extra=["--ignore-route-errors", "true"])
    runs: list[Run] = []
    t0 = time.perf_counter()
    sim = Simulation(net, opts).start()
    facts = {"sumo_start_s": round(time.perf_counter() - t0, 2), "signals_switched_off": len(sim.signals_off)}
    try:
        # libsumo: loaded only where a simulation runs (one per process)
        import libsumo as t

        vtype = add_phev_type(CAR_TYPE)
        t.vehicletype.setSpeedDeviation("DEFAULT_PEDTYPE", 0.0)  # every walk at the same pace in every run
        walkers = Walkers.from_simulation(walker_weight, seed)
        signals = Signals.capture()
        # Every trip's walks (origins, destinations, routes) drawn and routed once, before any
        # run: SUMO's pedestrian router answers differently once the simulation has moved on.
        r0 = time.perf_counter()
        plans = []
        for trip in trips:
            rng = trip_rng(seed, trip.trip_id)
            factor = float(np.clip(rng.normal(1.0, 0.1), 0.2, 2.0))
            walkers.rng = rng
            plans.append((factor, walkers.plan(route_xy(trip.edges), trip.hour,
                                               walkers_for_route(trip, density_of, index.length, walker_scale,
                                                                 walker_cap))))
        routing = time.perf_counter() - r0
        for trip, (factor, walks) in zip(trips, plans):
            t.vehicletype.setSpeedFactor(vtype, factor)
            for name in (trip.strategies or strategies):
                # The run's scene: nobody else's walkers, the signals as at the start, the trip's walks.
                for pid in t.person.getIDList():
                    t.person.remove(pid)
                signals.restore()
                n_w = walkers.add(walks)
                for _ in range(SETTLE_STEPS):  # let the walkers spread out before the car comes
                    sim.step()
                guarded = guard if isinstance(guard, bool) else name in guard
                steps = schedule(name, trip) if schedule is not None else None
                runs.append(_one_run(sim, t, trip, name, index, decide, budget_kwh, capacity_kwh, vtype, n_w, guarded,
                                     steps, (min_speed or {}).get(name, 0.0)))
                if on_run is not None:
                    on_run(runs[-1])
                if progress is not None:
                    progress()
        facts["walkers_added"] = walkers.n_added
        facts["walker_routing_s"] = round(routing, 2)
        facts["walk_edges"] = len(walkers.edges)
        facts["routes"] = summarise_routes(x.route for x in trips)  # gap fills, pieces left out, unmapped
    finally:
        sim.close()
    cols = ["trip_id", "strategy", "t", "sumo_edge_id", "persons_present"]
    parts = [r.steps.assign(trip_id=r.trip_id, strategy=r.strategy).rename(columns={"edge": "sumo_edge_id"})[cols]
             for r in runs if len(r.steps)]
    persons = pd.concat(parts, ignore_index=True) if parts else pd.DataFrame(columns=cols)
    return runs, persons, facts


#: The replay car's SUMO type (defined by :func:`_deterministic_car`).
CAR_TYPE = "kerb_phev_replay"


def _deterministic_car(path: Path) -> Path:
    """An additional file defining the replay car: the plug-in hybrid's size and speed (as
    :func:`pipeline.sumo.add_phev_type`), with every random draw of its driver switched off
    (Krauss dawdling ``sigma``, the same dawdling at minor links ``jmSigmaMinor``, the speed
    factor's spread ``speedDev``: its factor is set per trip) and no lane change but the
    route's (``lcSpeedGain``, ``lcKeepRight`` 0), so that a run depends on its scene only."""
    path.write_text(f'<additional>\n    <vType id="{CAR_TYPE}" length="4.48" maxSpeed="50" sigma="0" '
                    'jmSigmaMinor="0" speedDev="0" lcSpeedGain="0" lcKeepRight="0"/>\n</additional>\n')
    return path


@dataclass
class Signals:
    """Every signal's program, phase and time left in it, put back at the start of each run
    (fixed-time programs then run identically: every run meets the same lights)."""

    state: list[tuple[str, str, int, float]]

    @classmethod
    def capture(cls) -> "Signals":
        # libsumo: loaded only where a simulation runs (one per process)
        import libsumo as t

        now = t.simulation.getTime()
        return cls([(tl, t.trafficlight.getProgram(tl), t.trafficlight.getPhase(tl),
                     t.trafficlight.getNextSwitch(tl) - now) for tl in t.trafficlight.getIDList()])

    def restore(self) -> None:
        # libsumo: loaded only where a simulation runs (one per process)
        import libsumo as t

        for tl, prog, phase, left in self.state:
            t.trafficlight.setProgram(tl, prog)
            if prog != "off":
                t.trafficlight.setPhase(tl, phase)
                t.trafficlight.setPhaseDuration(tl, left)


def trip_rng(seed: int, trip_id: str) -> np.random.Generator:
    """The trip's own random stream (speed factor, walkers): the same whatever trips precede it."""
    return np.random.default_rng([int(seed), 7717, zlib.crc32(trip_id.encode())])


def _one_run(sim, t, trip: HeldOutTrip, name: str, index: FractionIndex, decide, budget_kwh: float,
             capacity_kwh: float, vtype: str, n_walkers: int, guard: bool = False,
             electric_steps: Collection[float] | None = None, min_speed_ms: float = 0.0) -> Run:
    index.reset(min_speed_ms)
    s0 = sim.time

    def clock() -> float:  # the run's own clock: every run of every trip departs at SETTLE_STEPS s
        return float(SETTLE_STEPS) + sim.time - s0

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
                          "t": clock()})
        # Driven step by step, the segment controller stays petrol and leaves the class to count().
        return x > 0 and electric_steps is None

    cut = {"at": None, "t": None, "used": 0.0, "step": 0.0}

    def exhausted() -> bool:
        if cut["at"] is not None:
            return True
        now, used = clock(), used_kwh()
        if now != cut["t"]:  # once per step: the largest step's energy of the run so far (the next
            # step may cost more than the last one: a start from a light after idling)
            cut["step"], cut["used"], cut["t"] = max(cut["step"], used - cut["used"]), used, now
        if used + cut["step"] >= budget_kwh:
            cut["at"] = now
            return True
        return False

    met: list[int] = []

    def next_class() -> None:  # driven step by step: the class of the coming step (ends at clock() + dt)
        ev = round(clock() + sim.step_length, 3) in electric_steps
        t.vehicle.setEmissionClass(planned.trip_id, PHEV_EV_CLASS if ev else PHEV_ICE_CLASS)

    def count(r) -> None:  # walkers on the car's edge now (a junction's inside has no pavement)
        index.speed_ms = r.speed_ms  # the controller sets the coming step's class right after this
        met.append(0 if r.edge.startswith(":") or not r.edge else len(t.edge.getLastStepPersonIDs(r.edge)))
        if electric_steps is not None:
            next_class()

    # One vehicle id for every run of the trip: nothing of SUMO's may tell the runs apart.
    planned = PlannedTrip(trip_id=f"{trip.trip_id}|{name}", route_k=0, edges=tuple(trip.edges),
                          depart_unix=clock(), ev_trip=False, charged_before=False)
    w0 = time.perf_counter()
    if guard:
        index.exhausted = exhausted
    try:
        d = drive_trip(sim, planned, clock(), index, battery, zone, vtype, None, max_s=3 * 3600.0, on_step=count,
                       on_insert=next_class if electric_steps is not None else None,
                       depart_pos=trip.depart_pos, arrival_pos=trip.arrival_pos)
    except KerbError as e:
        return Run(trip.trip_id, name, trip.hour, pd.DataFrame(), decisions, False, False,
                   time.perf_counter() - w0, 0.0, n_walkers, str(e))
    index.exhausted = None
    return Run(trip.trip_id, name, trip.hour, d.steps.assign(persons_present=np.asarray(met, float)), decisions, d.arrived, d.teleported,
               time.perf_counter() - w0, sim.time - s0, n_walkers, guard_cut=cut["at"] is not None,
               guard_cut_t=cut["at"])
