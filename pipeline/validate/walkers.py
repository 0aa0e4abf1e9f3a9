"""Walkers of the validation replay: drawn next to a trip's route by the hour's density.

Origins lie within ``WALKER_RADIUS_M`` of the route, drawn in proportion to the density of the
trip's hour on the SUMO edge; each walks to an edge 200-1200 m away (the rule of the
simulator's pedestrian day, :mod:`pipeline.simulate.pedestrians`). A trip's walks are drawn and
routed once (routing a walk costs ~10 ms on Dublin) and added to the trip's starting state.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

#: Walkers start within this distance of the route (m).
WALKER_RADIUS_M = 400.0
#: Walking speed used to turn persons/hour into persons present (m/s).
WALK_SPEED_MS = 1.3


@dataclass
class Walkers:
    """Pedestrian edges of the running simulation (read through libsumo, not sumolib: a city
    net is read once, by SUMO)."""

    edges: list[str]
    xy: np.ndarray
    length: np.ndarray
    weight_of: Callable[[str, int], float]
    rng: np.random.Generator
    n_added: int = 0
    tree: object = field(default=None, repr=False)

    @classmethod
    def from_simulation(cls, weight_of, seed: int) -> "Walkers":
        # libsumo: loaded only where a simulation runs (one per process)
        import libsumo as t

        ids, xy, ln = [], [], []
        for e in t.edge.getIDList():
            if e.startswith(":"):
                continue
            lane = f"{e}_0"
            if "pedestrian" not in t.lane.getAllowed(lane) and t.lane.getAllowed(lane):
                continue
            length = t.lane.getLength(lane)
            if length < 5.0:
                continue
            shp = t.lane.getShape(lane)
            ids.append(e)
            xy.append(((shp[0][0] + shp[-1][0]) / 2, (shp[0][1] + shp[-1][1]) / 2))
            ln.append(length)
        xy = np.array(xy, float).reshape(-1, 2)
        return cls(ids, xy, np.array(ln), weight_of, np.random.default_rng(seed + 7717), tree=cKDTree(xy))

    def plan(self, route_xy: np.ndarray, hour: int, n: int,
             dist_m: tuple[float, float] = (200.0, 1200.0)) -> list[tuple[int, float, tuple]]:
        """Draw up to ``n`` walks starting near the route, weighted by the hour's density (from
        :attr:`rng`): (origin edge, start position, stages)."""
        # libsumo: loaded only where a simulation runs (one per process)
        import libsumo as t

        if n <= 0 or len(self.edges) < 2:
            return []
        near = sorted(set(j for hits in self.tree.query_ball_point(route_xy, WALKER_RADIUS_M) for j in hits))
        if not near:
            return []
        w = np.array([self.weight_of(self.edges[j], hour) for j in near]) + 1e-3
        picks = self.rng.choice(near, size=n, p=w / w.sum())
        out = []
        for a in picks:
            cand = np.asarray(self.tree.query_ball_point(self.xy[a], dist_m[1]), dtype=np.int64)
            if len(cand):
                cand = cand[np.hypot(*(self.xy[cand] - self.xy[a]).T) >= dist_m[0]]
            if not len(cand):
                continue
            b = int(cand[int(self.rng.integers(len(cand)))])
            # depart 0: the same route whatever the time of the planning (the router weighs the walk by
            # the time it happens)
            stages = t.simulation.findIntermodalRoute(self.edges[a], self.edges[b], modes="", depart=0.0,
                                                      pType="DEFAULT_PEDTYPE")
            if not stages:
                continue
            out.append((int(a), float(self.rng.uniform(0.0, self.length[a])), tuple(stages)))
        return out

    def add(self, walks: Sequence[tuple[int, float, tuple]]) -> int:
        """Put the planned walks into the simulation now (new person ids each time)."""
        # libsumo: loaded only where a simulation runs (one per process)
        import libsumo as t

        for a, pos, stages in walks:
            pid = f"w{self.n_added}"
            t.person.add(pid, self.edges[a], pos, depart=-3)  # -3: depart now
            for st in stages:
                t.person.appendStage(pid, st)
            self.n_added += 1
        return len(walks)


def walkers_for_route(trip, density_of: Callable[[str, int], float], lengths: dict[str, float],
                      scale: float, cap: int) -> int:
    """Walkers to add for a trip (a :class:`pipeline.validate.replay.HeldOutTrip`): the persons present on the route's segments at the trip's hour
    (persons/hour × L / walking speed), times ``scale``, within [5, cap]."""
    present = sum(density_of(s, trip.hour) * lengths.get(s, 50.0) / (WALK_SPEED_MS * 3600.0) for s in trip.segments)
    return int(min(cap, max(5, round(scale * present))))


def route_xy(edges: Sequence[str]) -> np.ndarray:
    """Points along the route's edges (a few per lane shape), net coordinates."""
    # libsumo: loaded only where a simulation runs (one per process)
    import libsumo as t

    pts = []
    for e in edges:
        shp = t.lane.getShape(f"{e}_0")
        pts.extend(shp[:: max(1, len(shp) // 4)])
    return np.array(pts, float).reshape(-1, 2)


