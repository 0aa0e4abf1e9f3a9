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

#: A route store as the functions here take it: (route_id, segments, count) rows.
RouteRows = Iterable[tuple[str, Sequence[str], float]]

#: Marks "the trip ends here" in next-segment distributions (same convention as ``transitions``).
END = ""


def _remaining(segments: Sequence[str], origin: str, prefix: Sequence[str] | None) -> list[str] | None:
    """The part of a route from ``origin`` on, or None when the route is not consistent."""
    n = len(prefix) if prefix else 0
    for k, s in enumerate(segments):
        if s != origin:
            continue
        if n and (k + 1 < n or list(segments[k + 1 - n : k + 1]) != list(prefix)):
            continue
        return list(segments[k:])
    return None


def consistent_routes(routes: RouteRows, origin: str, prefix: Sequence[str] | None = None,
                      exact: bool = False) -> list[tuple[str, float | Fraction, list[str]]]:
    """The routes a car on ``origin`` (after ``prefix``) may be driving, with their counts.

    Parameters
    ----------
    routes : iterable of (route_id, segments, count)
    origin : str
        The segment the car is on.
    prefix : sequence of str, optional
        Segments driven so far this trip, ending with ``origin``.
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
    if prefix and prefix[-1] != origin:
        raise ValueError("prefix must end with the origin segment")
    kept = []
    for rid, segs, c in routes:
        if c <= 0:
            continue
        rest = _remaining(segs, origin, prefix)
        if rest is not None:
            kept.append((rid, Fraction(c) if exact else float(c), rest))
    return kept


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
    kept = consistent_routes(routes, origin, prefix, exact=exact)
    total = sum(c for _, c, _ in kept)
    out: dict = {}
    if not total:
        return out
    for _, c, rest in kept:
        for s in set(rest):
            out[s] = out.get(s, 0) + c
    return {s: (v / total) for s, v in out.items()}


def next_segment_probabilities(routes: RouteRows, origin: str, prefix: Sequence[str] | None = None) -> dict[str, float]:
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
    kept = consistent_routes(routes, origin, prefix)
    total = sum(c for _, c, _ in kept)
    out: dict[str, float] = {}
    for _, c, rest in kept:
        nxt = rest[1] if len(rest) > 1 else END
        out[nxt] = out.get(nxt, 0.0) + c / total
    return out
