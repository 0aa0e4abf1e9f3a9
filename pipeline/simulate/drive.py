"""Drive the planned trips in libsumo, one after another, recording every step.

One simulation serves the whole history: each trip inserts the car on its route, steps until
it arrives, and reads position, speed, electricity and exhaust per step. The EV habit decides
each segment's mode when the segment comes within one step's reach (:class:`ModeController`),
and the battery's state of charge follows SUMO's electricity output. Optional background traffic
(``background_vph`` random cars per hour) makes queues and slower speeds.
"""

from __future__ import annotations

import random
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pandas as pd

from pipeline.constructs.driver import DriverPlan, PlannedTrip
from pipeline.progress import track
from pipeline.sumo import ModeController, Simulation, add_phev_type, read_step

#: OSM highway classes of the driver's habitual EV zone (quiet streets).
QUIET_HIGHWAYS = frozenset({"residential", "living_street", "unclassified", "tertiary", "tertiary_link", "service"})

#: Columns of a trip's step table.
STEP_COLUMNS = ["trip_id", "step", "t", "lon", "lat", "speed_ms", "accel_ms2", "edge", "lane_pos", "segment_id",
                "ev", "elec_wh", "co2_mg", "nox_mg", "pmx_mg", "fuel_mg", "soc"]


@dataclass
class Battery:
    """HV battery: 4.4 kWh (2015 Prius Plug-in); the driver keeps ``reserve`` for hybrid use."""

    capacity_kwh: float = 4.4
    soc: float = 1.0
    reserve: float = 0.15

    def draw(self, wh: float) -> None:
        """Take (or with regeneration, return) ``wh`` watt-hours."""
        self.soc = min(1.0, max(0.0, self.soc - wh / (1000.0 * self.capacity_kwh)))


@dataclass
class DrivenTrip:
    """One trip as driven: the steps and what happened."""

    trip: PlannedTrip
    depart_unix: float
    steps: pd.DataFrame
    modes: dict
    teleported: bool
    arrived: bool


def habit(trip: PlannedTrip, battery: Battery, zone: Callable[[str], bool]) -> Callable:
    """The driver's EV rule for one trip: EV while SOC > reserve, everywhere on an EV trip, else
    only in the zone."""

    def decide(seg, _reading) -> bool:
        if seg is None or battery.soc <= battery.reserve:
            return False
        return trip.ev_trip or zone(seg)

    return decide


class Background:
    """Random background cars: ``vph`` per hour between random candidate edges."""

    def __init__(self, sim: Simulation, candidates: list[str], vph: float, seed: int):
        self.sim, self.candidates, self.vph = sim, candidates, vph
        self.rng = random.Random(seed + 7919)
        self.n = 0
        self.next_t = 0.0

    def tick(self) -> None:
        if self.vph <= 0:
            return
        now = self.sim.time
        while self.next_t <= now:
            self.next_t = now + self.rng.expovariate(self.vph / 3600.0)
            a, b = self.rng.sample(self.candidates, 2)
            edges, _ = self.sim.find_route(a, b)
            if len(edges) > 1:
                self.n += 1
                self.sim.add_vehicle(f"bg{self.n}", edges, "DEFAULT_VEHTYPE")


def drive_trip(sim: Simulation, trip: PlannedTrip, depart_unix: float, index, battery: Battery,
               zone: Callable[[str], bool], vtype: str, background: Background | None = None,
               max_s: float = 4 * 3600.0, lookahead: bool = True,
               on_step: Callable[[object], None] | None = None,
               on_insert: Callable[[], None] | None = None, depart_pos: float | None = None,
               arrival_pos: float | None = None) -> DrivenTrip:
    """Drive one trip to its end; see the module docstring.

    ``on_step``, when given, is called with every step's reading
    (:class:`pipeline.sumo.StepReading`) right after its row is recorded, so a caller can read
    more of the simulation at that step (the validation replay counts the walkers the car meets)
    or set the car's class for the next one; ``on_insert`` once the car is added and the
    controller has set its first class, before the first step. ``depart_pos`` / ``arrival_pos``
    (lane metres on the first / last edge) start and end the trip inside an edge (the
    validation replay drives a matched trip from where its first segment was entered); by
    default the car departs at the first edge's start and arrives at the last one's end.
    """
    # libsumo: loaded only where a simulation runs (one per process)
    import libsumo as t

    dt = sim.step_length
    vid = trip.trip_id
    route = list(trip.edges)
    ctl = ModeController(vid, route, index, habit(trip, battery, zone), dt, lookahead, depart_pos or 0.0)
    t0 = sim.time
    sim.add_vehicle(vid, route, vtype, depart_pos="base" if depart_pos is None else f"{depart_pos:.2f}",
                    arrival_pos="max" if arrival_pos is None else f"{arrival_pos:.2f}")
    ctl.before_step(None)
    if on_insert is not None:
        on_insert()
    rows = []
    teleported = arrived = False
    k = 0
    while sim.time - t0 < max_s:
        if background is not None:
            background.tick()
        sim.step()
        k += 1
        if vid in t.simulation.getStartingTeleportIDList():
            teleported = True
        if vid in t.simulation.getArrivedIDList():
            arrived = True
            break
        if vid not in t.vehicle.getIDList():
            continue  # insertion delayed
        r = read_step(vid, dt)
        battery.draw(r.elec_wh)
        nxt = route[r.route_index + 1] if r.route_index + 1 < len(route) else None
        seg = index.locate(r.edge, r.lane_pos, nxt)
        lon, lat = sim.lon_lat(r.x, r.y)
        rows.append((vid, k, depart_unix + (r.t - t0), lon, lat, r.speed_ms, r.accel_ms2, r.edge, r.lane_pos, seg,
                     r.ev, r.elec_wh, r.co2_mg, r.nox_mg, r.pmx_mg, r.fuel_mg, battery.soc))
        if on_step is not None:
            on_step(r)
        ctl.before_step(r)
    if not arrived and vid in t.vehicle.getIDList():
        t.vehicle.remove(vid)
    steps = pd.DataFrame(rows, columns=STEP_COLUMNS)
    return DrivenTrip(trip, depart_unix, steps, dict(ctl.modes), teleported, arrived)


def drive_history(sim: Simulation, plan: DriverPlan, index, zone: Callable[[str], bool], *,
                  capacity_kwh: float = 4.4, reserve: float = 0.15, min_gap_s: float = 600.0,
                  background_vph: float = 0.0, candidates: list[str] | None = None, seed: int = 0,
                  bg_warmup_s: float = 300.0, lookahead: bool = True):
    """Drive every planned trip in time order (generator of :class:`DrivenTrip`).

    A trip that would start before the previous one ended (plus ``min_gap_s`` parked) leaves
    later. The battery starts full and is charged to full where the plan says so. With
    background traffic, ``bg_warmup_s`` of traffic run before each trip.
    """
    vtype = add_phev_type()
    battery = Battery(capacity_kwh=capacity_kwh, reserve=reserve)
    bg = Background(sim, candidates or [], background_vph, seed) if background_vph > 0 and candidates else None
    free_at = -np.inf
    for trip in track(plan.trips, "driving", total=len(plan.trips)):
        if trip.charged_before:
            battery.soc = 1.0
        depart = max(trip.depart_unix, free_at + min_gap_s)
        depart = float(np.ceil(depart))
        if bg is not None:  # fill the streets before the car sets off
            for _ in range(int(round(bg_warmup_s / sim.step_length))):
                bg.tick()
                sim.step()
        d = drive_trip(sim, trip, depart, index, battery, zone, vtype, bg, lookahead=lookahead)
        free_at = float(d.steps["t"].iloc[-1]) if len(d.steps) else depart
        yield d
