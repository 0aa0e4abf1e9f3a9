"""What the planner knows of one vehicle, built once for every consumer.

``kerb plan`` / ``kerb export`` (all of the vehicle's trips, from the mined tables) and
``kerb validate`` (the training trips only) build the same :class:`PlanKnowledge`; the closed-form
schedules (:mod:`pipeline.plan.schedule`), the adaptive policy (:mod:`pipeline.plan.policy`), the
export and every validation strategy read it through the same accessors, so they fill gaps in the
same way.

The one rule for missing values (applied by the accessors, counted by :meth:`PlanKnowledge.gaps`):

* **EV energy** — a segment without ē_mean gets the vehicle's median ē_mean; an ē_max that is
  missing or NaN becomes ē_mean × the median ē_max/ē_mean ratio of the segments that have both
  (at least 1; the mining model's own rule, :func:`pipeline.mine.energy.median_ratio`), so a segment
  with no estimate at all gets median ē_mean × that ratio as ē_max. Negative values count 0 and
  a NaN never reaches a plan.
* **pedestrians** — a segment-hour without a density counts 0 persons;
* **flow** — a segment-hour without a flow counts a relative flow of 1 (neutral).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from pipeline.carfile import HOURS
from pipeline.constructs.route import DrivenTrip, Route
from pipeline.errors import KerbError
from pipeline.mine import energy as energy_mod
from pipeline.mine.allowance import realisation_allowance
from pipeline.mine.exhaust import exhaust_from_trips, exhaust_of
from pipeline.mine.markov import MarkovModel, count_transitions
from pipeline.mine.probability import RouteIndex
from pipeline.mine.routes import build_store, driven_trips

#: Pseudo-traversals of the vehicle's typical spread in :meth:`PlanKnowledge.spread`.
SPREAD_PRIOR_N = 3.0
#: Electric traversals a segment needs for its sd to count in the typical spread (cv).
SPREAD_MIN_N = 3


@dataclass
class PlanKnowledge:
    """The route store, ē_s, hourly d_s / f_s, the realisation allowance and the Markov model.

    Attributes
    ----------
    routes : list of (route_id, segments, count)
    e_mean, e_max : dict
        Segment -> kWh in EV mode (raw; read them through :meth:`energy`).
    density, flow : dict
        Segment -> array of 24 hourly values (persons / relative flow); see the module rule.
    fallback_kwh : float
        ē_mean of a segment without estimate (the vehicle's median ē_mean).
    max_ratio : float
        ē_max / ē_mean used where ē_max is missing (>= 1).
    allowance : pipeline.mine.allowance.Allowance, optional
        Per-segment realisation allowance (the reserve of Robust and of the policy); none = 0.
    markov : pipeline.mine.markov.MarkovModel, optional
        The first-order turn model the policy falls back to off the stored routes.
    density_known : dict
        Segment -> bool array of the hours that have a density (for the gap counts).
    """

    routes: list[Route]
    e_mean: dict[str, float]
    e_max: dict[str, float]
    density: dict[str, np.ndarray]
    flow: dict[str, np.ndarray] = field(default_factory=dict)
    fallback_kwh: float = 0.02
    allowance: object = None
    max_ratio: float = 1.0
    markov: object = None
    vehicle: str = ""
    density_known: dict[str, np.ndarray] = field(default_factory=dict)
    #: Segment -> NOx (mg) of one petrol traversal (``segment_exhaust``; :meth:`nox` fills gaps).
    exhaust: dict[str, float] = field(default_factory=dict)
    #: Routes since ignition for the policy's trie: the pieces of one trip joined in time order
    #: (:func:`whole_trips`); none = :attr:`routes`. A trip the matcher broke at a gap is several
    #: routes of the store, but one trip for the car, whose prefix runs on across the gap.
    trip_routes: list[Route] | None = None
    #: Segments of a :attr:`trip_routes` row -> its trips counted by UTC departure hour (24
    #: values): the policy's hour-dependent branch probabilities (:mod:`pipeline.plan.branching`).
    trip_hours: dict[tuple[str, ...], np.ndarray] = field(default_factory=dict)
    #: Segment -> (electric traversals n, population sd of their EV kWh) from the mining stats
    #: (``segment_energy.n`` / ``std_kwh``); read through :meth:`spread`.
    e_spread: dict[str, tuple[int, float]] = field(default_factory=dict)
    _index: RouteIndex | None = field(default=None, repr=False)

    @property
    def index(self) -> RouteIndex:
        """The route store indexed by segment (built once)."""
        if self._index is None:
            self._index = RouteIndex(self.routes)
        return self._index

    def energy(self, segs: Sequence[str], kind: str = "mean") -> np.ndarray:
        """EV energy (kWh) of ``segs``: ``kind`` = ``"mean"`` (ē) or ``"max"`` (ē_max), gaps filled."""
        if kind == "max":
            table, fb = self.e_max, self.fallback_kwh * self.max_ratio
        else:
            table, fb = self.e_mean, self.fallback_kwh
        e = np.array([float(table.get(s, fb)) for s in segs], dtype=float)
        return np.clip(np.where(np.isfinite(e), e, fb), 0.0, None)  # never NaN into a plan

    def spread(self, segs: Sequence[str], prior_n: float = SPREAD_PRIOR_N) -> np.ndarray:
        """sd (kWh) of one traversal's EV energy for ``segs``, pooled with the vehicle's typical
        spread: sd² = (n·s² + n0·(cv·ē)²) / (n + n0), with s the segment's own sd over its n
        electric traversals, cv the median sd/ē_mean of the segments seen at least
        :data:`SPREAD_MIN_N` times and n0 = ``prior_n`` pseudo-traversals — a segment seen once has
        s = 0, which says nothing about how its next traversal will differ (a red light or not)."""
        e = self.energy(segs, "mean")
        rel = [sd / self.e_mean[s] for s, (n, sd) in self.e_spread.items()
               if n >= SPREAD_MIN_N and np.isfinite(sd) and self.e_mean.get(s, 0.0) > 0]
        cv = float(np.median(rel)) if rel else 0.0
        n = np.array([float(self.e_spread.get(s, (0, 0.0))[0]) for s in segs])
        sd = np.array([float(self.e_spread.get(s, (0, 0.0))[1]) for s in segs])
        sd = np.where(np.isfinite(sd), sd, 0.0)
        den = np.maximum(n + prior_n, 1e-12)
        return np.sqrt((n * sd ** 2 + prior_n * (cv * e) ** 2) / den)

    def reserve(self, segment: str, wait: bool = True) -> float:
        """The realisation reserve of ``segment`` (kWh): what executing a share x > 0 of it can
        cost beyond x·ē_max (:mod:`pipeline.mine.allowance`); ``wait=False``: without the
        electric idling of a stop in front (a car that drives petrol while standing)."""
        if self.allowance is None:
            return 0.0
        return self.allowance.of(segment) if wait else self.allowance.moving(segment)

    def nox(self, segs: Sequence[str]) -> np.ndarray:
        """Petrol-mode NOx (mg) of ``segs``; a segment without one gets its ē_mean × the median
        NOx/ē_mean ratio of the segments that have both (so, where the exhaust is unknown, the
        weight falls back to the paper's ē proxy, scaled)."""
        e = self.energy(segs, "mean")
        if not self.exhaust:
            return e
        known = [s for s in self.exhaust if s in self.e_mean]
        ratio = energy_mod.median_ratio(pd.Series([self.exhaust[s] for s in known], dtype=float),
                                        pd.Series([self.e_mean[s] for s in known], dtype=float))
        out = np.array([float(self.exhaust.get(s, np.nan)) for s in segs], dtype=float)
        return np.clip(np.where(np.isfinite(out), out, e * ratio), 0.0, None)

    def d(self, segs: Sequence[str], hour: int) -> np.ndarray:
        """Pedestrians d_s at ``hour`` (0 where unknown)."""
        return np.array([float(self.density[s][hour]) if s in self.density else 0.0 for s in segs])

    def f(self, segs: Sequence[str], hour: int) -> np.ndarray:
        """Relative flow f_s at ``hour`` (1 where unknown)."""
        return np.array([float(self.flow[s][hour]) if s in self.flow else 1.0 for s in segs])

    def segments(self) -> list[str]:
        """Every segment of the route store, sorted."""
        return sorted({s for _, segs, _ in self.routes for s in segs})

    def gaps(self, segs: Sequence[str], kind: str = "mean") -> dict:
        """How many of ``segs`` (segment-hours) were filled by the module's rule."""
        table = self.e_max if kind == "max" else self.e_mean
        known = np.array([self.density_known.get(s, np.zeros(HOURS, bool)) if self.density_known
                          else (np.ones(HOURS, bool) if s in self.density else np.zeros(HOURS, bool)) for s in segs])
        return {"missing_energy_segments": sum(1 for s in segs if s not in self.e_mean or not np.isfinite(table.get(s, np.nan))),
                "missing_density_segment_hours": int((~known).sum()) if len(segs) else 0,
                "missing_flow_segment_hours": sum(HOURS for s in segs if s not in self.flow)}


#: Pluggable weights w_s(hour): the avoided exposure of driving s electric, by name.
#: Each takes (knowledge, segments, hour) and returns an array of weights.
WEIGHTS: dict[str, Callable[[PlanKnowledge, Sequence[str], int], np.ndarray]] = {
    # the paper's: pedestrians x EV energy (EV energy as a stand-in for the exhaust avoided)
    "ev_energy": lambda k, segs, hour: k.d(segs, hour) * k.energy(segs, "mean"),
    # what is avoided: pedestrians x the segment's petrol-mode NOx (pipeline.mine.exhaust)
    "exhaust": lambda k, segs, hour: k.d(segs, hour) * k.nox(segs),
}


def _energy_tables(en: pd.DataFrame) -> tuple[dict, dict, float, float]:
    """(ē_mean, ē_max, fallback, ratio) from a frame ``segment_id, mean_kwh, max_kwh`` (the rule above)."""
    e_mean = {s: float(v) for s, v in zip(en["segment_id"], en["mean_kwh"].astype(float)) if np.isfinite(v)}
    raw_max = dict(zip(en["segment_id"], en["max_kwh"].astype(float)))
    segs = list(e_mean)
    ratio = max(energy_mod.median_ratio(pd.Series([raw_max.get(s, np.nan) for s in segs], dtype=float),
                                        pd.Series([e_mean[s] for s in segs], dtype=float)), 1.0)
    e_max = {s: float(v) for s, v in raw_max.items() if np.isfinite(v)}
    for s, m in e_mean.items():
        if s not in e_max:
            e_max[s] = m * ratio
    fallback = float(np.median(list(e_mean.values()))) if e_mean else 0.02
    return e_mean, e_max, fallback, ratio


def spread_table(en: pd.DataFrame) -> dict[str, tuple[int, float]]:
    """Segment -> (electric traversals n, population sd of their EV kWh) of an energy frame's
    observed rows (``segment_energy`` / :func:`pipeline.mine.energy.observed_stats` columns ``n``
    and ``std_kwh``); model rows (n = 0) and a frame without those columns give none."""
    if "n" not in en or "std_kwh" not in en:
        return {}
    return {s: (int(n), float(sd)) for s, n, sd in zip(en["segment_id"], en["n"], en["std_kwh"].astype(float))
            if pd.notna(n) and int(n) > 0}


def _hourly(con, table: str, column: str) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Segment -> 24 values (0 persons / flow 1 where missing) and the known mask."""
    fill = 0.0 if table == "pedestrian_density" else 1.0
    out: dict[str, np.ndarray] = {}
    known: dict[str, np.ndarray] = {}
    rows = con.execute(f"SELECT segment_id, hour, {column} FROM {table} "
                       f"WHERE hour BETWEEN 0 AND {HOURS - 1} AND {column} IS NOT NULL").fetchall()
    for s, h, v in rows:
        if s not in out:
            out[s], known[s] = np.full(HOURS, fill), np.zeros(HOURS, bool)
        out[s][h] = max(float(v), 0.0)
        known[s][h] = True
    return out, known


def whole_trips(pieces) -> list:
    """The matched pieces of each trip joined in time order (consecutive repeats collapsed), one
    :class:`pipeline.constructs.route.DrivenTrip` per trip, oldest first: what the car drives
    between ignition and stop, whatever gaps the matcher found."""
    by: dict[str, list] = {}
    for p in pieces:
        by.setdefault(p.trip_id, []).append(p)
    out = []
    for tid, ps in by.items():
        segs = [s for p in ps for s in p.segments]
        segs = [s for i, s in enumerate(segs) if i == 0 or segs[i - 1] != s]
        out.append(DrivenTrip(ps[0].vehicle_id, tid, 0, segs, ps[0].t_start, ps[-1].t_end))
    return out


def trip_routes(pieces) -> list[Route]:
    """Route store rows of :func:`whole_trips` (the policy's trie)."""
    return [Route(str(r), tuple(s), float(c)) for r, s, c in build_store(whole_trips(pieces)).routes() if c > 0]


def utc_hour(t) -> int:
    """Hour of day (UTC, as the density tables and the export's thresholds are kept) of a
    timestamp; 12 when unknown."""
    if t is None:
        return 12
    ts = pd.Timestamp(t)
    return int((ts.tz_convert("UTC") if ts.tzinfo else ts).hour)


def trip_route_hours(pieces) -> dict[tuple[str, ...], np.ndarray]:
    """Trips of each :func:`trip_routes` sequence counted by UTC departure hour."""
    out: dict[tuple[str, ...], np.ndarray] = {}
    for t in whole_trips(pieces):
        out.setdefault(tuple(t.segments), np.zeros(HOURS))[utc_hour(t.t_start)] += 1.0
    return out


def build(con, vehicle: str, routes, energy: pd.DataFrame, allowance=None, markov=None,
          exhaust: dict[str, float] | None = None) -> PlanKnowledge:
    """The one builder: routes, an energy frame (``segment_id, mean_kwh, max_kwh``), the city's
    hourly densities and flows, an allowance and a Markov model -> :class:`PlanKnowledge`."""
    routes = [Route(str(r), tuple(s), float(c)) for r, s, c in routes if c > 0]
    if not routes:
        raise KerbError(f"vehicle {vehicle!r}: no routes to plan from (run `kerb mine` first)")
    if energy.empty:
        raise KerbError(f"vehicle {vehicle!r}: no EV energy estimates (table 'segment_energy' is empty; "
                        "run `kerb mine` first)")
    e_mean, e_max, fallback, ratio = _energy_tables(energy)
    if not e_mean:
        raise KerbError(f"vehicle {vehicle!r}: no finite mean_kwh in the EV energy estimates")
    dens, dk = _hourly(con, "pedestrian_density", "persons")
    flow, _ = _hourly(con, "segment_flow", "flow")
    return PlanKnowledge(routes=routes, e_mean=e_mean, e_max=e_max, density=dens, flow=flow, fallback_kwh=fallback,
                         allowance=allowance, max_ratio=ratio, markov=markov, vehicle=vehicle, density_known=dk,
                         exhaust=dict(exhaust or {}), e_spread=spread_table(energy))


def from_tables(con, vehicle: str, with_allowance: bool = True) -> PlanKnowledge:
    """Knowledge from all of ``vehicle``'s trips as mined (``routes``, ``segment_energy``,
    first-order ``transitions``); the allowance from all its matched traversals."""
    rows = con.execute("SELECT route_id, segments, count FROM routes WHERE vehicle_id = ? AND count > 0 "
                       "ORDER BY route_id", [vehicle]).fetchall()
    if not rows:
        raise KerbError(f"vehicle {vehicle!r}: no routes in table 'routes' (run `kerb mine` first)")
    en = con.execute("SELECT segment_id, mean_kwh, max_kwh, n, std_kwh FROM segment_energy WHERE vehicle_id = ? "
                     "AND mean_kwh IS NOT NULL", [vehicle]).df()
    trans = con.execute("SELECT from_segment_id, to_segment_id, count FROM transitions WHERE vehicle_id = ? "
                        "AND (context IS NULL OR len(context) = 0)", [vehicle]).fetchall()
    markov = MarkovModel({((), a, b): int(n) for a, b, n in trans}, order=1) if trans else None
    allowance = None
    if with_allowance:
        ids = {t for (t,) in con.execute("SELECT DISTINCT trip_id FROM matched_segments WHERE vehicle_id = ?",
                                         [vehicle]).fetchall()}
        allowance = realisation_allowance(con, vehicle, ids) if ids else None

    k = build(con, vehicle, rows, en, allowance, markov, exhaust_of(con, vehicle))
    pieces = list(driven_trips(con, vehicle))
    k.trip_routes, k.trip_hours = trip_routes(pieces) or None, trip_route_hours(pieces)
    return k


def from_trips(con, vehicle: str, train) -> PlanKnowledge:
    """Knowledge from a subset of trips (validation's training pieces): the route store, ē_s,
    the allowance and the Markov model rebuilt from them with the mining stage's own functions."""
    train = list(train)
    store = build_store(train)
    routes = store.routes()
    if not routes:
        raise KerbError(f"vehicle {vehicle!r}: no training routes left after holding out trips")
    train_ids = {p.trip_id for p in train}
    trav = energy_mod.traversal_energy(con, vehicle)
    trav = trav[trav["trip_id"].isin(train_ids)]
    if trav["electric"].any():
        obs = energy_mod.observed_stats(trav)
        mod, _ = energy_mod.model_stats(con, trav, obs)
        en = pd.concat([f for f in (obs, mod) if len(f)], ignore_index=True)
    else:
        # No decoded signals for the training trips (e.g. GPS-only history): the mined table.
        en = con.execute("SELECT segment_id, mean_kwh, max_kwh, n, std_kwh FROM segment_energy WHERE vehicle_id = ? "
                         "AND mean_kwh IS NOT NULL", [vehicle]).df()
    if en.empty:
        raise KerbError(f"vehicle {vehicle!r}: no electric traversals in the training trips (ē_s unknown)")
    markov = MarkovModel(count_transitions((p.segments for p in train), 1), 1)

    k = build(con, vehicle, routes, en, realisation_allowance(con, vehicle, train_ids), markov,
              exhaust_from_trips(con, vehicle, train_ids))
    k.trip_routes, k.trip_hours = trip_routes(train) or None, trip_route_hours(train)
    return k
