"""Value types of route mining: a driven trip and a stored route."""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime


@dataclass
class DrivenTrip:
    """One matched trip (or matched piece of a trip) as a canonical segment sequence.

    Attributes
    ----------
    vehicle_id, trip_id : str
    piece : int
        Matched piece of the trip (a trip broken by a GPS gap has several).
    segments : list of str
        Segment ids in driving order, consecutive repeats collapsed and partly covered
        end segments trimmed (see :func:`pipeline.mine.routes.canonical_sequence`).
    t_start, t_end : datetime, optional
        First entry and last exit time.
    """

    vehicle_id: str
    trip_id: str
    piece: int
    segments: list[str]
    t_start: datetime | None = None
    t_end: datetime | None = None


@dataclass
class StoredRoute:
    """One entry of a vehicle's bounded route store.

    Attributes
    ----------
    route_id : str
        Derived from the segment sequence (same sequence, same id).
    segments : tuple of str
    count : int
        N_t, how many trips drove exactly this sequence.
    first_seen, last_seen : datetime, optional
    """

    route_id: str
    segments: tuple[str, ...]
    count: int = 0
    first_seen: datetime | None = None
    last_seen: datetime | None = None
