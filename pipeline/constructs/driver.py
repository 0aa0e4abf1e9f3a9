"""The driver (of the drive-history simulator): its habitual routes, its plan, its trips."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class HabitualRoute:
    """One of the driver's habitual routes from home, as SUMO edges.

    Attributes
    ----------
    route_k : int
        1-based number (route 1 is the most frequent, as in the paper).
    edges : tuple of str
        SUMO edges in driving order (connected; starts on the home edge).
    frequency : float
        Configured share of habitual trips that take this route.
    length_m : float
    """

    route_k: int
    edges: tuple[str, ...]
    frequency: float
    length_m: float


@dataclass(frozen=True)
class PlannedTrip:
    """A trip the driver will make.

    Attributes
    ----------
    trip_id : str
        ``<vehicle>-<nnnn>`` in time order.
    route_k : int
        Habitual route number, or 0 for a one-off trip.
    edges : tuple of str
    depart_unix : float
        Planned departure (UTC, seconds since the epoch); the drive may push it later when the
        previous trip is still under way.
    ev_trip : bool
        The driver's habit for this trip: electric wherever the battery allows (True) or only in
        the quiet-street zone (False).
    charged_before : bool
        The battery was charged (to full) before this trip (overnight at home).
    """

    trip_id: str
    route_k: int
    edges: tuple[str, ...]
    depart_unix: float
    ev_trip: bool
    charged_before: bool


@dataclass
class DriverPlan:
    """Everything the driver model decided before driving."""

    vehicle_id: str
    home_edge: str
    routes: list[HabitualRoute]
    trips: list[PlannedTrip]
    params: dict = field(default_factory=dict)
