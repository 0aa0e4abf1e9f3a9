"""The driver model: a home, K overlapping habitual routes with frequencies, a trip calendar.

As in the paper's case study, every habitual route starts at the same place (home) and the
routes overlap: they are fastest routes from home to destinations chosen so that each route
shares at least ``min_shared_m`` of its beginning with another (fastest routes from one origin
form a tree, so overlaps are prefixes). Trips pick route k with the configured frequency
(default 40/30/20/10 %) or, with a small share, go somewhere else once (a one-off trip).
Departures cluster at weekday commute peaks; weekends are flatter and quieter.
"""

from __future__ import annotations

import math
import random
from collections.abc import Callable, Mapping, Sequence
from datetime import datetime, timezone


from pipeline.constructs.driver import DriverPlan, HabitualRoute, PlannedTrip
from pipeline.errors import KerbError
from pipeline.geometry import GEOD

#: The paper's route frequencies (routes 1-4).
PAPER_FREQUENCIES = (0.4, 0.3, 0.2, 0.1)

FindRoute = Callable[[str, str], tuple[list[str], float]]


def default_frequencies(k: int) -> tuple[float, ...]:
    """The paper's 40/30/20/10 for four routes, else weights k, k-1, ..., 1 normalised."""
    if k == 4:
        return PAPER_FREQUENCIES
    w = [k - i for i in range(k)]
    return tuple(x / sum(w) for x in w)


def has_uturn(edges: Sequence[str]) -> bool:
    """True when a route turns back onto the reverse of an edge (netconvert names the twin of
    ``123#0`` ``-123#0``). SUMO's turnaround links are often red for good at signals, so such a
    route would stand at the light until the jam teleport; drivers do not habitually U-turn."""
    return any(a == "-" + b or b == "-" + a for a, b in zip(edges, edges[1:]))


def _no_uturn(find_route: FindRoute) -> FindRoute:
    def f(a: str, b: str):
        edges, length = find_route(a, b)
        return ([], 0.0) if has_uturn(edges) else (edges, length)

    return f


def distance_m(a: tuple[float, float], b: tuple[float, float]) -> float:
    """Geodesic distance (m) between two (lat, lon) points."""
    return float(GEOD.inv(a[1], a[0], b[1], b[0])[2])


def edges_near(positions: Mapping[str, tuple[float, float]], centre: tuple[float, float],
               radius_m: float, what: str = "--home-near") -> list[str]:
    """The edges whose position lies within ``radius_m`` of ``centre`` (sorted, for determinism).

    Used to put the driver where something is measured (for example the footfall counters of
    a city core): the home edge, and optionally the destinations, are drawn among these.

    Parameters
    ----------
    positions : mapping of str to (lat, lon)
        A representative point of every candidate edge (WGS84 degrees).
    centre : (float, float)
        (lat, lon) of the point.
    radius_m : float
        Geodesic radius (m).
    what : str
        Option named in the error.

    Returns
    -------
    list of str

    Raises
    ------
    KerbError
        When the radius is not positive or no edge lies within it (names the nearest distance).
    """
    if not radius_m > 0:
        raise KerbError(f"{what}: radius {radius_m} m must be > 0")
    lat0, lon0 = centre
    if not (-90.0 <= lat0 <= 90.0 and -180.0 <= lon0 <= 180.0):
        raise KerbError(f"{what} {lat0},{lon0}: expected LAT,LON in degrees")
    names = sorted(positions)
    if not names:
        raise KerbError(f"{what}: no candidate edges to choose from")
    lats = [positions[e][0] for e in names]
    lons = [positions[e][1] for e in names]
    _, _, dist = GEOD.inv([lon0] * len(names), [lat0] * len(names), lons, lats)
    near = [e for e, d in zip(names, dist) if d <= radius_m]
    if not near:
        raise KerbError(f"{what} {lat0},{lon0}: no drivable edge within {radius_m:.0f} m "
                        f"(the nearest is {min(dist):.0f} m away)")
    return near


def _shared_prefix_m(a: Sequence[str], b: Sequence[str], edge_len: Callable[[str], float]) -> float:
    m = 0.0
    for x, y in zip(a, b):
        if x != y:
            break
        m += edge_len(x)
    return m


def choose_routes(find_route: FindRoute, edge_len: Callable[[str], float], candidates: Sequence[str],
                  rng: random.Random, k: int, len_range_m: tuple[float, float] = (1500.0, 5000.0),
                  min_shared_m: float = 200.0, homes_to_try: int = 30, dests_per_home: int = 60,
                  dest_candidates: Sequence[str] | None = None
                  ) -> tuple[str, list[tuple[list[str], float]]]:
    """Pick a home edge and K overlapping habitual routes from it.

    Parameters
    ----------
    find_route : callable
        ``(from_edge, to_edge) -> (edges, length_m)``; empty edges when unreachable.
    edge_len : callable
        Length of an edge (m).
    candidates : sequence of str
        Edges allowed as home, and as destination unless ``dest_candidates`` is given (sorted,
        for determinism).
    rng : random.Random
    k : int
        Number of routes.
    len_range_m : (float, float)
        Accepted route lengths.
    min_shared_m : float
        Each route after the first shares at least this much of its start with an earlier one.
    homes_to_try, dests_per_home : int
        Search effort: homes drawn, destinations tried per home.
    dest_candidates : sequence of str, optional
        Edges allowed as destination (sorted); default ``candidates``.

    Returns
    -------
    home_edge, [(edges, length_m), ...]

    Raises
    ------
    KerbError
        When no home with K such routes is found (network too small for ``len_range_m``).
    """
    lo, hi = len_range_m
    dests = list(candidates if dest_candidates is None else dest_candidates)
    best: tuple[str, list] | None = None
    for _ in range(homes_to_try):
        home = rng.choice(candidates)
        found: list[tuple[list[str], float]] = []
        for dest in rng.sample(dests, min(dests_per_home, len(dests))):
            if dest == home:
                continue
            edges, length = find_route(home, dest)
            if not edges or not (lo <= length <= hi):
                continue
            # A route that ends on another route is a prefix of it, not a separate habit.
            if any(edges[-1] in set(r) or r[-1] in set(edges) for r, _ in found):
                continue
            if found and max(_shared_prefix_m(edges, r, edge_len) for r, _ in found) < min_shared_m:
                continue
            found.append((edges, length))
            if len(found) == k:
                return home, found
        if best is None or len(found) > len(best[1]):
            best = (home, found)
    n = len(best[1]) if best else 0
    raise KerbError(
        f"no home with {k} overlapping routes of {lo:.0f}-{hi:.0f} m found (best had {n}); "
        "try fewer --routes or a shorter --route-length range"
    )


def trip_calendar(n_trips: int, days: int, start_date: str, rng: random.Random) -> list[float]:
    """Departure times (unix s, UTC) of ``n_trips`` over ``days`` days, sorted.

    Weekdays weigh 1, weekend days 0.5. On weekdays 40 % of departures fall in the morning peak
    (N(8:00, 40 min)), 40 % in the evening peak (N(17:30, 50 min)), the rest uniformly over
    10:00-20:00; weekend departures are N(13:00, 2.5 h) within 8:00-21:00.
    """
    try:
        d0 = datetime.strptime(start_date, "%Y-%m-%d").replace(tzinfo=timezone.utc)
    except ValueError:
        raise KerbError(f"--start-date {start_date!r}: expected YYYY-MM-DD") from None
    if days < 1 or n_trips < 1:
        raise KerbError(f"--days ({days}) and --trips ({n_trips}) must be at least 1")
    base = d0.timestamp()
    weights = [1.0 if datetime.fromtimestamp(base + 86400 * i, timezone.utc).weekday() < 5 else 0.5
               for i in range(days)]
    out = []
    for _ in range(n_trips):
        day = rng.choices(range(days), weights=weights)[0]
        weekday = weights[day] == 1.0
        if weekday:
            u = rng.random()
            h = rng.gauss(8.0, 0.67) if u < 0.4 else rng.gauss(17.5, 0.83) if u < 0.8 else rng.uniform(10, 20)
        else:
            h = rng.gauss(13.0, 2.5)
        h = min(max(h, 6.0 if weekday else 8.0), 21.0)
        out.append(base + 86400 * day + round(h * 3600.0))
    return sorted(out)


def plan_driver(vehicle_id: str, find_route: FindRoute, edge_len: Callable[[str], float],
                candidates: Sequence[str], *, seed: int = 0, n_routes: int = 4,
                frequencies: Sequence[float] | None = None, n_trips: int = 200, days: int = 60,
                start_date: str = "2026-01-05", one_off_share: float = 0.05, ev_trip_share: float = 0.35,
                charge_prob: float = 0.8, len_range_m: tuple[float, float] = (1500.0, 5000.0),
                min_shared_m: float = 200.0, home_candidates: Sequence[str] | None = None,
                dest_candidates: Sequence[str] | None = None, placement: dict | None = None) -> DriverPlan:
    """Make the driver: home, habitual routes, and the planned trips.

    Parameters
    ----------
    vehicle_id : str
    find_route, edge_len, candidates :
        See :func:`choose_routes`.
    seed : int
    n_routes : int
        K habitual routes.
    frequencies : sequence of float, optional
        Shares of the habitual routes (normalised); default :func:`default_frequencies`.
    n_trips, days, start_date :
        Calendar (see :func:`trip_calendar`).
    one_off_share : float
        Share of trips to a one-off destination.
    ev_trip_share : float
        Share of trips on which the driver keeps EV mode on wherever the battery allows.
    charge_prob : float
        Chance that the car is charged overnight (the first trip starts full).
    home_candidates, dest_candidates : sequence of str, optional
        Subsets of ``candidates`` the home edge and the destinations (habitual and one-off) are
        drawn from (see :func:`edges_near`); default ``candidates``.
    placement : dict, optional
        How those subsets were chosen, recorded in the plan's parameters.

    Returns
    -------
    DriverPlan
    """
    freqs = tuple(frequencies) if frequencies else default_frequencies(n_routes)
    if len(freqs) != n_routes or any(f < 0 for f in freqs) or sum(freqs) <= 0:
        raise KerbError(f"--frequencies {list(freqs)}: need {n_routes} non-negative shares")
    freqs = tuple(f / sum(freqs) for f in freqs)
    if not 0.0 <= one_off_share < 1.0:
        raise KerbError(f"--one-off-share {one_off_share}: must be in [0, 1)")
    rng = random.Random(seed)
    find_route = _no_uturn(find_route)
    homes = list(candidates if home_candidates is None else home_candidates)
    dests = list(candidates if dest_candidates is None else dest_candidates)
    home, found = choose_routes(find_route, edge_len, homes, rng, n_routes, len_range_m, min_shared_m,
                                dest_candidates=dests)
    routes = [HabitualRoute(k + 1, tuple(e), freqs[k], round(length, 3)) for k, (e, length) in enumerate(found)]
    departs = trip_calendar(n_trips, days, start_date, rng)
    habitual_ends = {r.edges[-1] for r in routes}
    trips: list[PlannedTrip] = []
    last_day = None
    width = max(4, len(str(n_trips)))
    for i, t in enumerate(departs):
        day = int(t // 86400)
        charged = last_day is None or (day != last_day and rng.random() < charge_prob)
        last_day = day
        if rng.random() < one_off_share:
            edges: list[str] = []
            for _ in range(50):
                dest = rng.choice(dests)
                if dest in habitual_ends:
                    continue
                edges, length = find_route(home, dest)
                if edges and len_range_m[0] * 0.5 <= length <= len_range_m[1]:
                    break
                edges = []
            route_k = 0 if edges else 1
            if not edges:  # nowhere else reachable: the trip becomes a habitual one
                edges = list(routes[0].edges)
        else:
            route_k = rng.choices(range(1, n_routes + 1), weights=freqs)[0]
            edges = list(routes[route_k - 1].edges)
        trips.append(PlannedTrip(f"{vehicle_id}-{i + 1:0{width}d}", route_k, tuple(edges), float(t),
                                 rng.random() < ev_trip_share, charged))
    params = dict(seed=seed, n_routes=n_routes, frequencies=list(freqs), n_trips=n_trips, days=days,
                  start_date=start_date, one_off_share=one_off_share, ev_trip_share=ev_trip_share,
                  charge_prob=charge_prob, len_range_m=list(len_range_m), min_shared_m=min_shared_m)
    if placement:
        params["placement"] = dict(placement)
    return DriverPlan(vehicle_id, home, routes, trips, params)


def chi_square(observed: Sequence[int], expected_share: Sequence[float]) -> dict:
    """Pearson χ² of observed route counts against configured shares.

    Returns
    -------
    dict
        ``chi2``, ``dof``, ``p_value`` (scipy), ``expected`` counts.
    """
    # scipy: start-up time; only this computation needs it
    from scipy.stats import chisquare

    n = sum(observed)
    exp = [n * s for s in expected_share]
    if n == 0 or len(observed) < 2:
        return {"chi2": math.nan, "dof": 0, "p_value": math.nan, "expected": exp}
    r = chisquare(list(observed), exp)
    return {"chi2": float(r.statistic), "dof": len(observed) - 1, "p_value": float(r.pvalue), "expected": exp}
