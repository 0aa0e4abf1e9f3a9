"""Value types of route mining: a driven trip and a stored route (the pipeline's one route type)."""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime
from typing import NamedTuple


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


class Route(NamedTuple):
    """A stored route: its segments in driving order and how often it was driven.

    The one route type of the pipeline: the route store's entries (:mod:`pipeline.mine.routes`),
    the rows of table ``routes``, a planning instance's routes (:mod:`pipeline.plan.instance`) and
    what :mod:`pipeline.mine.probability` reads. A named tuple, so code that unpacks
    ``(route_id, segments, count)`` reads it as it is.

    Attributes
    ----------
    route_id : str
        Derived from the segment sequence in the store (same sequence, same id); any string in
        an instance file.
    segments : tuple of str
    count : float
        N_t, how many trips drove exactly this sequence (a whole number in the store; a weight
        in an instance file).
    """

    route_id: str
    segments: tuple[str, ...]
    count: float
