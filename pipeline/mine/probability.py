"""The paper's route-based prediction: p(R) and p_s^i from a route store.

On segment r_i, the routes through r_i have probabilities p(R_t) = N_t / sum_j N_j, and the
probability of driving segment s is p_s^i = sum of p(R_t) over those routes that contain s.
Only the part of each route from r_i onwards counts: segments already behind the car are
not "in the future" (this matters only when the origin is not a route's first segment).
A prefix (segments already driven this trip, ending at r_i) keeps only the routes that were
driven through that prefix.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from fractions import Fraction

from pipeline.constructs.route import Route

#: A route store as the functions here take it: :class:`pipeline.constructs.route.Route` rows
#: (a named tuple: any ``(route_id, segments, count)`` row reads the same).
RouteRows = Iterable[Route]

#: Marks "the trip ends here" in next-segment distributions (same convention as ``transitions``).
END = ""


class RouteIndex:
    """A route store indexed by segment, for repeated questions (prediction, evaluation).

    Parameters
    ----------
    routes : iterable of (route_id, segments, count)
        Routes with count <= 0 are left out.
    """

    def __init__(self, routes: RouteRows):
        self.routes = [(rid, list(segs), c) for rid, segs, c in routes if c > 0]
        self._occ: dict[str, list[tuple[int, int]]] = {}
        for r, (_, segs, _) in enumerate(self.routes):
            for k, s in enumerate(segs):
                self._occ.setdefault(s, []).append((r, k))

    def __len__(self) -> int:
        return len(self.routes)

    def consistent(self, origin: str, prefix: Sequence[str] | None = None, backoff: bool = False,
                   exact: bool = False) -> tuple[list[tuple[str, float | Fraction, list[str]]], list[str] | None]:
        """Routes a car on ``origin`` after ``prefix`` may be driving, and the prefix used.

        Parameters
        ----------
        origin : str
        prefix : sequence of str, optional
            Segments driven so far this trip, ending with ``origin``.
        backoff : bool
            When no route contains the whole prefix, use the longest tail of it that some
            route contains (down to the origin alone) instead of answering "no route".
        exact : bool
            Counts as :class:`fractions.Fraction`.

        Returns
        -------
        (list of (route_id, count, remaining_segments), list or None)
            Each route once, from its first occurrence of ``origin`` that agrees with the
            prefix; the prefix actually required (None: the origin alone).

        Raises
        ------
        ValueError
            When ``prefix`` does not end with ``origin``.
        """
        if prefix and prefix[-1] != origin:
            raise ValueError("prefix must end with the origin segment")
        hist = list(prefix) if prefix else [origin]
        n = len(hist)
        agree = []
        # One backward walk per occurrence of the origin: how much of the prefix it agrees with.
        for r, k in self._occ.get(origin, []):
            segs, m = self.routes[r][1], 1
            while m < n and m <= k and segs[k - m] == hist[n - 1 - m]:
                m += 1
            agree.append((r, k, m))
        need = max((m for _, _, m in agree), default=0) if backoff else n
        kept, done = [], set()
        for r, k, m in agree:
            if m >= need and r not in done:
                done.add(r)
                rid, segs, c = self.routes[r]
                kept.append((rid, Fraction(c) if exact else float(c), segs[k:]))
        return kept, (hist[n - need:] if need > 1 else None)


def _index(routes: RouteRows | RouteIndex) -> RouteIndex:
    return routes if isinstance(routes, RouteIndex) else RouteIndex(routes)


def consistent_routes(routes: RouteRows | RouteIndex, origin: str, prefix: Sequence[str] | None = None,
                      exact: bool = False) -> list[tuple[str, float | Fraction, list[str]]]:
    """The routes a car on ``origin`` (after ``prefix``) may be driving, with their counts.

    Parameters
    ----------
    routes : iterable of (route_id, segments, count), or a :class:`RouteIndex`
    origin : str
        The segment the car is on.
    prefix : sequence of str, optional
        Segments driven so far this trip, ending with ``origin``; only routes driven
        through all of it remain.
    exact : bool
        Counts as :class:`fractions.Fraction` instead of float.

    Returns
    -------
    list of (route_id, count, remaining_segments)
        ``remaining_segments`` starts with ``origin``; routes with count <= 0 are left out.

    Raises
    ------
    ValueError
        When ``prefix`` does not end with ``origin``.
    """
    return _index(routes).consistent(origin, prefix, exact=exact)[0]


def distributions(kept: list[tuple[str, float | Fraction, list[str]]]) -> tuple[dict, dict]:
    """(p_s, next-segment distribution) from consistent routes and their counts."""
    total = sum(c for _, c, _ in kept)
    p: dict = {}
    nxt: dict = {}
    if not total:
        return p, nxt
    for _, c, rest in kept:
        for s in dict.fromkeys(rest):  # ordered: float sums must not depend on the hash seed
            p[s] = p.get(s, 0) + c
        key = rest[1] if len(rest) > 1 else END
        nxt[key] = nxt.get(key, 0) + c
    return {s: v / total for s, v in p.items()}, {s: v / total for s, v in nxt.items()}


def route_probabilities(routes: RouteRows, origin: str, prefix: Sequence[str] | None = None) -> dict[str, float]:
    """p(R) for every stored route consistent with being on ``origin`` after ``prefix``.

    Parameters
    ----------
    routes : iterable of (route_id, segments, count)
    origin : str
        The segment the car is on.
    prefix : sequence of str, optional
        Segments driven so far this trip, ending with ``origin``.

    Returns
    -------
    dict
        route_id -> probability (sums to 1), empty when no route passes ``origin``.
    """
    kept = consistent_routes(routes, origin, prefix)
    total = sum(c for _, c, _ in kept)
    return {rid: c / total for rid, c, _ in kept} if total > 0 else {}


def segment_probabilities(routes: RouteRows, origin: str, prefix: Sequence[str] | None = None,
                          exact: bool = False) -> dict[str, float | Fraction]:
    """p_s^i for every segment on a route through ``origin`` (the paper's formula).

    Parameters
    ----------
    routes : iterable of (route_id, segments, count)
    origin : str
    prefix : sequence of str, optional
        Segments driven so far this trip, ending with ``origin``.
    exact : bool
        Return :class:`fractions.Fraction` values (integer counts), e.g. to check the worked
        example exactly.

    Returns
    -------
    dict
        segment_id -> p_s; ``p[origin] == 1`` whenever any route passes the origin.
    """
    return distributions(consistent_routes(routes, origin, prefix, exact=exact))[0]


def next_segment_probabilities(routes: RouteRows, origin: str,
                               prefix: Sequence[str] | None = None) -> dict[str, float]:
    """Distribution of the segment after ``origin`` under the route model (``END`` = trip ends).

    Parameters
    ----------
    routes : iterable of (route_id, segments, count)
    origin : str
    prefix : sequence of str, optional

    Returns
    -------
    dict
        next segment id (or ``END``) -> probability; empty when no route passes ``origin``.
    """
    return {s: float(v) for s, v in distributions(consistent_routes(routes, origin, prefix))[1].items()}
