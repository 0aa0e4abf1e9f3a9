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


def route_probabilities(
    routes: Iterable[tuple[str, Sequence[str], float]],
    origin: str,
    prefix: Sequence[str] | None = None,
) -> dict[str, float]:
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
    if prefix and prefix[-1] != origin:
        raise ValueError("prefix must end with the origin segment")
    kept = [(rid, float(c)) for rid, segs, c in routes if c > 0 and _remaining(segs, origin, prefix) is not None]
    total = sum(c for _, c in kept)
    return {rid: c / total for rid, c in kept} if total > 0 else {}


def segment_probabilities(
    routes: Iterable[tuple[str, Sequence[str], float]],
    origin: str,
    prefix: Sequence[str] | None = None,
    exact: bool = False,
) -> dict[str, float | Fraction]:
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
    routes = list(routes)
    kept = []
    for rid, segs, c in routes:
        if c <= 0:
            continue
        rest = _remaining(segs, origin, prefix)
        if rest is not None:
            kept.append((Fraction(c) if exact else float(c), set(rest)))
    total = sum(c for c, _ in kept)
    out: dict = {}
    if not total:
        return out
    for c, segs in kept:
        for s in segs:
            out[s] = out.get(s, 0) + c
    return {s: (v / total) for s, v in out.items()}
