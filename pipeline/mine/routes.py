"""Route store per vehicle: the distinct segment sequences driven, with counts N_t.

The paper assumes a car stores "up to 100 routes"; after that "any new route replaces an
older rare route". :class:`RouteStore` does exactly that: a new sequence, when the store is
full, replaces the route with the lowest count, ties broken by the oldest ``last_seen``
(then by route id, so the result never depends on dict order).

A matched trip rarely starts or ends exactly at a segment boundary: the first and last
segments are often only partly driven (``matched_segments.fraction``). Two drives of the
same habitual route that start a few metres apart would otherwise look like different
routes, so :func:`canonical_sequence` drops end segments covered less than
``min_fraction`` before the sequence is stored.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable, Iterator, Sequence
from datetime import datetime

import duckdb

from pipeline.constructs.route import DrivenTrip, Route

#: The paper's figure for how many routes a car keeps.
DEFAULT_CAPACITY = 100

#: End segments driven less than this fraction of their length are trimmed.
DEFAULT_MIN_FRACTION = 0.5


def route_id_of(segments: Sequence[str]) -> str:
    """Stable id of a segment sequence (same sequence, same id, on every machine)."""
    return "R" + hashlib.sha1("\x1f".join(segments).encode()).hexdigest()[:12]


def canonical_sequence(segments: Sequence[str], fractions: Sequence[float | None] | None = None,
                       min_fraction: float = DEFAULT_MIN_FRACTION) -> list[str]:
    """The sequence a trip counts as in the route store.

    Parameters
    ----------
    segments : sequence of str
        Matched segments in driving order.
    fractions : sequence of float, optional
        Covered fraction of each (NULL/None = fully covered).
    min_fraction : float
        First/last segments covered less than this are dropped (a one-segment trip keeps
        its segment: something was driven).

    Returns
    -------
    list of str
        Consecutive repeats collapsed (a matcher may split one traversal in two).
    """
    segs = list(segments)
    fr = [1.0 if f is None else float(f) for f in (fractions or [None] * len(segs))]
    while len(segs) > 1 and fr[0] < min_fraction:
        segs, fr = segs[1:], fr[1:]
    while len(segs) > 1 and fr[-1] < min_fraction:
        segs, fr = segs[:-1], fr[:-1]
    out: list[str] = []
    for s in segs:
        if not out or out[-1] != s:
            out.append(s)
    return out


def driven_trips(con: duckdb.DuckDBPyConnection, vehicle: str | None = None,
                 min_fraction: float = DEFAULT_MIN_FRACTION) -> Iterator[DrivenTrip]:
    """Every matched trip piece of ``vehicle`` (or all vehicles), oldest first.

    Parameters
    ----------
    con : duckdb.DuckDBPyConnection
    vehicle : str, optional
    min_fraction : float
        See :func:`canonical_sequence`.

    Yields
    ------
    DrivenTrip
        Pieces of one trip are separate sequences: a gap between them means the segments
        in between are unknown, and gluing the pieces would invent a transition.
    """
    where, params = ("WHERE vehicle_id = ?", [vehicle]) if vehicle else ("", [])
    rows = con.execute(
        f"""SELECT vehicle_id, trip_id, coalesce(piece, 0) AS piece,
                   list(segment_id ORDER BY seq), list(fraction ORDER BY seq),
                   min(t_enter), max(t_exit)
            FROM matched_segments {where}
            GROUP BY vehicle_id, trip_id, coalesce(piece, 0)
            ORDER BY vehicle_id, min(t_enter) NULLS LAST, trip_id, piece""",
        params,
    ).fetchall()
    for vid, tid, piece, segs, fracs, t0, t1 in rows:
        seq = canonical_sequence(segs, fracs, min_fraction)
        if seq:
            yield DrivenTrip(vid, tid, int(piece), seq, t0, t1)


class RouteStore:
    """A bounded store of driven routes and their counts (the paper's on-board route memory).

    Parameters
    ----------
    capacity : int
        Most routes kept (default 100). A new route arriving when full replaces the rarest
        one (lowest count; ties: least recently seen).
    """

    def __init__(self, capacity: int = DEFAULT_CAPACITY):
        if capacity < 1:
            raise ValueError(f"capacity must be at least 1 (got {capacity})")
        self.capacity = int(capacity)
        self._routes: dict[tuple[str, ...], Route] = {}
        # When each stored sequence was last driven (None: never dated), for the eviction order.
        self._last_seen: dict[tuple[str, ...], datetime | None] = {}
        self.evicted = 0

    def __len__(self) -> int:
        return len(self._routes)

    def add(self, segments: Sequence[str], seen: datetime | None = None, count: int = 1) -> Route:
        """Record one drive of ``segments`` (a canonical sequence) seen at ``seen``."""
        key = tuple(segments)
        r = self._routes.get(key)
        if r is None:
            if len(self._routes) >= self.capacity:
                victim = min(self._routes.values(), key=self._rarity)
                del self._routes[victim.segments], self._last_seen[victim.segments]
                self.evicted += 1
            r = Route(route_id_of(key), key, 0)
            self._last_seen[key] = seen
        r = self._routes[key] = r._replace(count=r.count + count)
        last = self._last_seen[key]
        if seen is not None and (last is None or seen > last):
            self._last_seen[key] = seen
        return r

    def _rarity(self, r: Route):
        # Lowest count first, then the least recently seen (never-dated routes count as oldest).
        last = self._last_seen[r.segments]
        return (r.count, last is not None, last or datetime.min, r.route_id)

    def last_seen(self, r: Route) -> datetime | None:
        """When a trip last drove the stored route ``r`` (None: never dated)."""
        return self._last_seen[r.segments]

    def routes(self) -> list[Route]:
        """The stored routes, most frequent first (the rows :mod:`pipeline.mine.probability` reads)."""
        return sorted(self._routes.values(), key=lambda r: (-r.count, r.route_id))


def build_store(trips: Iterable[DrivenTrip], capacity: int = DEFAULT_CAPACITY) -> RouteStore:
    """Feed trips (oldest first) into a new :class:`RouteStore`."""
    store = RouteStore(capacity)
    for t in trips:
        store.add(t.segments, t.t_end or t.t_start)
    return store


def write_routes(con: duckdb.DuckDBPyConnection, vehicle: str, store: RouteStore) -> int:
    """Replace ``vehicle``'s rows of ``routes`` by the store's content; returns rows written."""
    con.execute("DELETE FROM routes WHERE vehicle_id = ?", [vehicle])
    rows = [(vehicle, r.route_id, list(r.segments), r.count, store.last_seen(r)) for r in store.routes()]
    if rows:
        con.executemany(
            "INSERT INTO routes (vehicle_id, route_id, segments, count, last_seen) VALUES (?, ?, ?, ?, ?)", rows
        )
    return len(rows)


def load_routes(con: duckdb.DuckDBPyConnection, vehicle: str) -> list[Route]:
    """``vehicle``'s stored routes, most frequent first."""
    return [
        Route(rid, tuple(segs), int(c))
        for rid, segs, c in con.execute(
            "SELECT route_id, segments, count FROM routes WHERE vehicle_id = ? ORDER BY count DESC, route_id",
            [vehicle],
        ).fetchall()
    ]
