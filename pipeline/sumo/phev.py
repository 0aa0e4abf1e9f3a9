"""The plug-in hybrid in SUMO: HBEFA4 classes, the vehicle type, per-step readings, the mode switch."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

#: HBEFA4 plug-in hybrid (petrol, Euro 6d) in electric mode: zero exhaust, electricity in Wh/s.
PHEV_EV_CLASS = "HBEFA4/PC_PHEV_petrol_Euro-6d_(El)"
#: The same car burning petrol: exhaust in mg/s, no electricity.
PHEV_ICE_CLASS = "HBEFA4/PC_PHEV_petrol_Euro-6d_(P)"

#: Upper bound of a passenger car's acceleration in SUMO (m/s^2), for the look-ahead.
_MAX_ACCEL = 3.0


def add_phev_type(type_id: str = "kerb_phev", ev: bool = True, length_m: float = 4.48,
                  max_speed_ms: float = 50.0) -> str:
    """Create the plug-in hybrid vehicle type in the running simulation.

    A copy of SUMO's default passenger car (Krauss driver) with the HBEFA4 PHEV emission class
    (2015 Prius Plug-in: 4.48 m long). The class is later switched per vehicle by
    :class:`ModeController`.

    Returns
    -------
    str
        The type id.
    """
    # libsumo: loaded only where a simulation runs (one per process)
    import libsumo as t

    if type_id not in t.vehicletype.getIDList():
        t.vehicletype.copy("DEFAULT_VEHTYPE", type_id)
        t.vehicletype.setLength(type_id, length_m)
        t.vehicletype.setMaxSpeed(type_id, max_speed_ms)
    t.vehicletype.setEmissionClass(type_id, PHEV_EV_CLASS if ev else PHEV_ICE_CLASS)
    return type_id


@dataclass
class StepReading:
    """What one vehicle did in the last step (amounts over the step, not rates)."""

    t: float
    edge: str
    lane_pos: float
    route_index: int
    x: float
    y: float
    speed_ms: float
    accel_ms2: float
    elec_wh: float
    co2_mg: float
    nox_mg: float
    pmx_mg: float
    fuel_mg: float
    ev: bool


def read_step(veh_id: str, step_length: float) -> StepReading:
    """Read a vehicle's state and its energy/exhaust over the last step.

    SUMO reports electricity in Wh/s and exhaust/fuel in mg/s; they are multiplied by the step
    length so that sums over steps are amounts.
    """
    # libsumo: loaded only where a simulation runs (one per process)
    import libsumo as t

    v = t.vehicle
    x, y = v.getPosition(veh_id)
    return StepReading(
        t=t.simulation.getTime(),
        edge=v.getRoadID(veh_id),
        lane_pos=v.getLanePosition(veh_id),
        route_index=v.getRouteIndex(veh_id),
        x=x,
        y=y,
        speed_ms=v.getSpeed(veh_id),
        accel_ms2=v.getAcceleration(veh_id),
        elec_wh=v.getElectricityConsumption(veh_id) * step_length,
        co2_mg=v.getCO2Emission(veh_id) * step_length,
        nox_mg=v.getNOxEmission(veh_id) * step_length,
        pmx_mg=v.getPMxEmission(veh_id) * step_length,
        fuel_mg=v.getFuelConsumption(veh_id) * step_length,
        ev=v.getEmissionClass(veh_id) == PHEV_EV_CLASS,
    )


class ModeController:
    """Switch a vehicle between EV and petrol class one step before it enters a segment.

    SUMO computes a step's emissions with the class in force *during* the step and books them
    where the vehicle is at its end. So before each step the controller looks at every segment
    the car can reach within the step (at most ``(v + a_max·dt)·dt`` metres ahead, junction
    internal ``:`` edges counting as the start of the next edge, i.e. the next segment) and uses
    the EV class when any of them is driven electrically. Exhaust therefore never lands on an EV
    segment; the price is that the last step before an EV segment may run electric.

    Parameters
    ----------
    veh_id : str
    route : list of str
        The vehicle's route (normal edges, as given to SUMO).
    index : object
        Segment lookup with ``locate(edge, pos, next_edge)`` and ``on_edge(edge)`` (see
        :class:`pipeline.simulate.segmap.SegmentIndex`).
    decide : callable
        ``(segment_id, reading) -> bool`` (True = EV), called once per segment and trip when the
        segment first comes within reach; its answer holds for the whole traversal.
    step_length : float
    lookahead : bool
        False switches only once the car is on the segment (the naive way, which leaks the
        first step's exhaust onto EV segments); kept for the ablation in ``bench_simulate``.
    start_pos : float
        Lane position on the first edge where the vehicle is inserted (its ``departPos``): the
        segments before it on that edge are never driven, so never decided.
    """

    def __init__(self, veh_id: str, route: Sequence[str], index,
                 decide: Callable[[str | None, StepReading | None], bool], step_length: float,
                 lookahead: bool = True, start_pos: float = 0.0):
        self.veh_id = veh_id
        self.route = list(route)
        self.index = index
        self.decide = decide
        self.dt = step_length
        self.lookahead = lookahead
        self.start_pos = float(start_pos)
        self.modes: dict[str | None, bool] = {}
        self._current: bool | None = None
        self._lengths: dict[str, float] = {}

    def _edge_length(self, edge: str) -> float:
        if edge not in self._lengths:
            # libsumo: loaded only where a simulation runs (one per process)
            import libsumo as t

            self._lengths[edge] = t.lane.getLength(f"{edge}_0")
        return self._lengths[edge]

    def mode_of(self, seg: str | None, reading: StepReading | None) -> bool:
        """The (decided once) mode of a segment."""
        if seg not in self.modes:
            self.modes[seg] = bool(self.decide(seg, reading))
        return self.modes[seg]

    def reachable(self, route_index: int, edge: str, pos: float, reach_m: float) -> list[str | None]:
        """Every segment :meth:`locate` can return on the stretch [pos, pos + reach_m] of the route."""
        if edge.startswith(":") or edge == "":
            # On a junction: what follows is the next route edge from its start.
            route_index, pos = route_index + 1, 0.0
        out: list[str | None] = []
        while route_index < len(self.route):
            e = self.route[route_index]
            out.append(self.index.locate(e, pos))
            out.extend(s for s, a, _ in self.index.on_edge(e) if pos < a <= pos + reach_m)
            reach_m -= max(0.0, self._edge_length(e) - pos)
            if reach_m < 0:
                break
            route_index, pos = route_index + 1, 0.0
        return out

    def before_step(self, reading: StepReading | None) -> bool:
        """Set the class for the coming step from the vehicle's current state; returns EV?."""
        if not self.lookahead:
            nxt = None if reading is None or reading.route_index + 1 >= len(self.route) else self.route[reading.route_index + 1]
            ahead = [self.index.locate(self.route[0], self.start_pos) if reading is None
                     else self.index.locate(reading.edge, reading.lane_pos, nxt)]
        elif reading is None:  # not inserted yet: it appears at its departure position
            ahead = self.reachable(0, self.route[0], self.start_pos, 10.0 + _MAX_ACCEL * self.dt * self.dt)
        else:
            reach = (reading.speed_ms + _MAX_ACCEL * self.dt) * self.dt + 0.5
            ahead = self.reachable(reading.route_index, reading.edge, reading.lane_pos, reach)
        ev = any(self.mode_of(s, reading) for s in ahead)
        if ev != self._current:
            # libsumo: loaded only where a simulation runs (one per process)
            import libsumo as t

            t.vehicle.setEmissionClass(self.veh_id, PHEV_EV_CLASS if ev else PHEV_ICE_CLASS)
            self._current = ev
        return ev
