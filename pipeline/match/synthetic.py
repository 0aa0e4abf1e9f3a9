"""Synthetic traces with known truth: a random drive over the segment graph plus GPS noise.

Used by the tests and the benchmark where no simulator ground truth exists (and to score
peers on exactly the same traces). Deterministic for a given seed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely

from pipeline.geometry import to_lonlat
from pipeline.match.compact import MatchNetwork


@dataclass
class SyntheticTrace:
    """One simulated trip: noisy fixes and the true segment sequence."""

    t: np.ndarray
    lon: np.ndarray
    lat: np.ndarray
    x: np.ndarray
    y: np.ndarray
    truth: list[int]
    truth_fraction: list[float]


def random_route(net: MatchNetwork, rng: np.random.Generator, length_m: float) -> list[int]:
    """The shortest drive between a random origin and a destination ~``length_m`` away.

    Shortest routes between random places look like real trips (no random-walk zig-zags,
    no turning around at every dead end). The distance is straight-line from the origin.
    """
    # scipy: start-up time; only this computation needs it
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import dijkstra

    src = np.repeat(np.arange(net.n), np.diff(net.succ_ptr))
    graph = csr_matrix((net.length[src] + 1e-3, (src, net.succ_idx)), shape=(net.n, net.n))
    mid = np.array([net.xy[net.geom_ptr[i]] for i in range(net.n)])
    for _ in range(50):
        o = int(rng.integers(net.n))
        d_straight = np.hypot(*(mid - mid[o]).T)
        far = np.flatnonzero(np.abs(d_straight - 0.7 * length_m) < 0.3 * length_m)
        if len(far) == 0:
            far = np.argsort(d_straight)[-20:]
        dist, pred = dijkstra(graph, indices=o, return_predecessors=True)
        ok = far[np.isfinite(dist[far])]
        if len(ok) == 0:
            continue
        d = int(ok[rng.integers(len(ok))])
        route = [d]
        while route[-1] != o:
            route.append(int(pred[route[-1]]))
        route = route[::-1]
        if any(net.rev[a] == b for a, b in zip(route, route[1:])):
            continue  # a turnaround at a dead end: rare in real drives, draw another
        return route
    return [int(rng.integers(net.n))]


def make_trace(net: MatchNetwork, seed: int, length_m: float = 3000.0, interval_s: float = 1.0,
               sigma_m: float = 5.0, speed_mps: float = 12.0, t0: float = 1.7e9) -> SyntheticTrace:
    """Drive a random route at a varying speed and sample noisy fixes every ``interval_s``.

    Parameters
    ----------
    net : MatchNetwork
    seed : int
        Seeds the route, the speed profile and the noise.
    length_m, interval_s, sigma_m, speed_mps : float
        Route length, sampling interval, GPS noise sigma (per axis), mean speed.
    t0 : float
        Epoch seconds of the first fix.
    """
    rng = np.random.default_rng(seed)
    route = random_route(net, rng, length_m)
    line = shapely.line_merge(shapely.MultiLineString([net.lines[i] for i in route]))
    if line.geom_type != "LineString":  # pieces touch end to end; concatenate the coordinates
        coords = np.concatenate([shapely.get_coordinates(net.lines[i]) for i in route])
        line = shapely.LineString(coords)
    total = line.length
    # Speed varies smoothly between 0.4x and 1.6x of the mean (city driving).
    n_steps = max(2, int(total / (speed_mps * 0.4 * interval_s)) + 2)
    v = speed_mps * (1.0 + 0.6 * np.sin(np.cumsum(rng.normal(0, 0.3, n_steps))))
    s = np.concatenate([[0.0], np.cumsum(v * interval_s)])
    s = s[s <= total]
    pts = shapely.line_interpolate_point(line, s)
    xy = shapely.get_coordinates(pts) + rng.normal(0.0, sigma_m, (len(s), 2))
    inv = to_lonlat(net.crs)
    lon, lat = inv.transform(xy[:, 0], xy[:, 1])
    t = t0 + interval_s * np.arange(len(s))
    # Truth: the segments actually reached by the sampled span.
    # Truth: the segments the sampled span covers (the last one partly).
    cum = np.cumsum(net.length[route])
    end = s[-1] * (cum[-1] / total)
    last = min(int(np.searchsorted(cum, end)), len(route) - 1)
    frac = [1.0] * (last + 1)
    seg_len = net.length[route[last]]
    frac[-1] = float(np.clip((end - (cum[last] - seg_len)) / seg_len, 0.0, 1.0)) if seg_len > 0 else 1.0
    return SyntheticTrace(t=t, lon=np.asarray(lon), lat=np.asarray(lat), x=xy[:, 0], y=xy[:, 1],
                          truth=route[: last + 1], truth_fraction=frac)
