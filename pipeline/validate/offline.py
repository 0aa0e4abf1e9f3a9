"""A policy driven offline on a held-out trip's stored extremes (no SUMO).

A validated database (``kerb validate ... --strategies ...,hindsight``) holds, per held-out trip,
what its **all-electric** and **all-petrol** replays realised per traversal (EV kWh, NOx × d_s =
exposure; ``validation_segments`` rows of the runs ``all_ev`` / ``all_petrol``, aligned by
:func:`pipeline.validate.hindsight.align`). :func:`drive` runs a strategy's decision rule on that
trip's true traversal sequence — the shipped file read by :class:`pipeline.vehicle.Trip` as on
the car (:func:`car_decider`), or a reference strategy of
:func:`pipeline.validate.strategies.decide_fraction` (:func:`reference_decider`) — with the
car's budget guard, and composes each traversal's energy and exposure linearly between its two
extremes: ``e = e_P + x·(e_E − e_P)``, ``exposure = w_P + x·(w_E − w_P)``. :func:`score` gives the
columns of ``kerb validate``. ``python -m bench policy_lab`` compares policy variants with it.

What the traversal composition leaves out (so it ranks policies, the replay confirms them): the
electric idling of a stop and the head-first execution (the head of a segment after a junction
holds more than its share of the NOx). The step-level composition (:func:`drive_steps`, on the
runs' steps, :func:`step_frame`) has both: it executes x as the replay does.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from pipeline.validate import hindsight as hs
from pipeline.validate.metrics import hindsight_share, reductions
from pipeline.validate.pieces import base_segment
from pipeline.validate.strategies import Context, decide_fraction
from pipeline.vehicle import electric_now

#: The replay's rule: a share under half a metre is not worth a mode switch.
MIN_EV_M = 0.5


@dataclass
class LabTrip:
    """One held-out trip as the lab drives it: its traversals and their two extremes."""

    trip_id: str
    hour: int
    trav: pd.DataFrame   # hs.align columns: segment_id, occ, seq, <c>_p, <c>_e, density


def lab_trips(con, vehicle: str) -> list[LabTrip]:
    """Held-out trips of the last validate run that have both extreme runs."""
    hours = dict(con.execute("SELECT trip_id, hour FROM validation WHERE vehicle_id = ? AND strategy = ?",
                             [vehicle, hs.EV_RUN]).fetchall())
    seg = con.execute("SELECT * FROM validation_segments WHERE vehicle_id = ? AND strategy IN (?, ?) "
                      "ORDER BY trip_id, strategy, seq", [vehicle, hs.EV_RUN, hs.PETROL_RUN]).df()
    out = []
    for tid, g in seg.groupby("trip_id", sort=True):
        if tid.startswith("route:") or tid not in hours:
            continue
        e, p = g[g["strategy"] == hs.EV_RUN], g[g["strategy"] == hs.PETROL_RUN]
        if len(e) and len(p):
            out.append(LabTrip(tid, int(hours[tid]), hs.align(e, p)))
    return out


def drive(trip: LabTrip, new_trip, budget_kwh: float, guard: bool = True) -> dict:
    """Drive ``trip`` under the strategy ``new_trip() -> decide(segment, prefix, energy_left, hour) -> x``.

    Returns
    -------
    dict
        energy_used_kwh, exposure_nox_density, overrun_kwh, guard_cut (the guard lowered an x).
    """
    t = trip.trav
    seg = t["segment_id"].to_numpy()
    ee, ep = t["elec_kwh_e"].to_numpy(float), t["elec_kwh_p"].to_numpy(float)
    we, wp = t["exposure_nox_density_e"].to_numpy(float), t["exposure_nox_density_p"].to_numpy(float)
    length = t["length_m_e"].to_numpy(float)
    decide = new_trip()
    used, expo, cut = 0.0, 0.0, False
    prefix: list[str] = []
    for i, s in enumerate(seg):
        if not prefix or prefix[-1] != s:
            prefix.append(s)
        left = budget_kwh - used
        x = min(max(float(decide(s, prefix, left, trip.hour)), 0.0), 1.0)  # every entry: the car's cursor
        x = x if left > 0 else 0.0
        if x * length[i] < MIN_EV_M:
            x = 0.0
        extra = ee[i] - ep[i]
        if guard and x > 0 and extra > 0 and used + ep[i] + x * extra > budget_kwh:
            x, cut = max(0.0, (budget_kwh - used - ep[i]) / extra), True
        used += ep[i] + x * extra
        expo += wp[i] + x * (we[i] - wp[i])
    return {"energy_used_kwh": used, "exposure_nox_density": expo,
            "overrun_kwh": max(0.0, used - budget_kwh), "guard_cut": cut}


def car_decider(car):
    """The exported file read as on the car: a new :class:`pipeline.vehicle.Trip` per trip."""
    def new_trip():
        trip = car.trip()
        return lambda seg, prefix, left, hour: trip.enter(seg, left, hour).x
    return new_trip


def reference_decider(name: str, k, trip: LabTrip | None = None):
    """A strategy of :func:`pipeline.validate.strategies.decide_fraction` (``oracle``: told the
    rest of ``trip``'s driven sequence)."""
    segs = list(trip.trav["segment_id"]) if trip is not None else []

    def new_trip():
        at = {"i": -1, "last": None}

        def decide(seg, prefix, left, hour):
            if seg != at["last"]:
                at["i"], at["last"] = at["i"] + 1, seg
            rest = segs[at["i"]:] if name == "oracle" else None
            return decide_fraction(name, k, Context(seg, list(prefix), left, hour, rest))
        return decide
    return new_trip


def score(rows: pd.DataFrame, budget_kwh: float) -> pd.DataFrame:
    """The validate columns per strategy from per-trip rows (trip_id, strategy, energy, exposure)."""
    red = reductions(rows, "none_opt").set_index("strategy")
    share = hindsight_share(rows, "none_opt")[0].set_index("strategy")
    out = []
    for name, g in rows.groupby("strategy", sort=False):
        used = g["energy_used_kwh"] / budget_kwh
        out.append({"strategy": name, "trips": len(g), "over_1wh": int((g["overrun_kwh"] > 1e-3).sum()),
                    "max_over_wh": round(1000 * float(g["overrun_kwh"].max()), 1),
                    "budget_used": round(float(used.median()), 3),
                    "red_vs_none_opt": round(float(red.loc[name, "median"]), 3) if name in red.index else None,
                    "red_q25": round(float(red.loc[name, "q25"]), 3) if name in red.index else None,
                    "red_q75": round(float(red.loc[name, "q75"]), 3) if name in red.index else None,
                    "share_hindsight": round(float(share.loc[name, "median"]), 3) if name in share.index else None,
                    "exposure_sum": round(float(g["exposure_nox_density"].sum()), 0)})
    return pd.DataFrame(out)


# -- step level: the execution inside a segment ------------------------------------------------
# The replay drives every run of a trip on one trajectory, and SUMO's energy and exhaust of a step
# depend only on the step's speed, acceleration and class. So a trip's all-electric and
# all-petrol runs, kept step by step (:func:`step_frame`), give any per-step execution of a
# policy exactly — head first, one step early, the guard, and a speed rule — without SUMO.

#: Columns of :func:`step_frame` (one row per step of a run).
STEP_COLUMNS = ["trip_id", "strategy", "hour", "t", "seg", "speed_ms", "accel_ms2", "elec_kwh", "nox_mg", "density"]


def step_frame(runs, density_of) -> pd.DataFrame:
    """The steps of a trip's finished all-electric / all-petrol runs (:data:`STEP_COLUMNS`)."""
    out = []
    for r in runs:
        if r.error or r.steps is None or r.steps.empty or r.strategy not in (hs.EV_RUN, hs.PETROL_RUN):
            continue
        st = r.steps
        seg = [base_segment(x) for x in st["segment_id"]]
        out.append(pd.DataFrame({"trip_id": r.trip_id, "strategy": r.strategy, "hour": r.hour, "t": st["t"].to_numpy(float),
                                 "seg": seg, "speed_ms": st["speed_ms"].to_numpy(float),
                                 "accel_ms2": st["accel_ms2"].to_numpy(float),
                                 "elec_kwh": st["elec_wh"].to_numpy(float) / 1000.0, "nox_mg": st["nox_mg"].to_numpy(float),
                                 "density": [density_of(s, r.hour) if s else 0.0 for s in seg]}))
    return pd.concat(out, ignore_index=True) if out else pd.DataFrame(columns=STEP_COLUMNS)


@dataclass
class StepTrip:
    """One held-out trip step by step: the all-electric run's steps beside the all-petrol run's."""

    trip_id: str
    hour: int
    seg: list            # segment of each step (None: a junction's inside or no segment)
    speed: np.ndarray    # m/s at the end of each step (the class of step i is set after step i-1)
    dist: np.ndarray     # metres driven in each step
    cost: np.ndarray     # kWh electric minus petrol, per step
    base: np.ndarray     # kWh of the step in petrol
    gain: np.ndarray     # exposure (NOx × d_s) petrol minus electric, per step
    expo_p: float        # the trip's exposure all petrol


def step_trips(frame: pd.DataFrame, dt: float = 1.0) -> list[StepTrip]:
    """:class:`StepTrip` per trip of :func:`step_frame` whose two runs have the same steps."""
    out = []
    for tid, g in frame.groupby("trip_id", sort=True):
        e, p = g[g["strategy"] == hs.EV_RUN], g[g["strategy"] == hs.PETROL_RUN]
        if not len(e) or len(e) != len(p) or list(e["seg"].fillna("")) != list(p["seg"].fillna("")):
            continue  # not one trajectory (a teleport): left out, as the bound does
        we = e["nox_mg"].to_numpy(float) * e["density"].to_numpy(float)
        wp = p["nox_mg"].to_numpy(float) * p["density"].to_numpy(float)
        ee, ep = e["elec_kwh"].to_numpy(float), p["elec_kwh"].to_numpy(float)
        segs = [x if isinstance(x, str) else None for x in e["seg"]]  # None comes back as NaN
        out.append(StepTrip(tid, int(e["hour"].iloc[0]), segs, e["speed_ms"].to_numpy(float),
                            e["speed_ms"].to_numpy(float) * dt, ee - ep, ep, wp - we, float(np.sum(wp))))
    return out


def best_window(trip: StepTrip, a: int, b: int, x: float, length: float, k: int = 10) -> float:
    """Hindsight placement of an electric window of x·L metres in the traversal of steps a..b-1:
    the start (of ``k`` + 1 evenly spaced ones) whose steps avoid the most exposure per kWh —
    the ceiling of "where in the segment" (lead 2 of issue #13); 0 is head first."""
    into = np.concatenate([[0.0], np.cumsum(trip.dist[a:b])])[:-1]
    best, best_r = 0.0, -np.inf
    for o in np.linspace(0.0, max(length - x * length, 0.0), k + 1):
        m = (into >= o - 1e-9) & (into < o + x * length - 1e-9)
        c, g = float(trip.cost[a:b][m].sum()), float(trip.gain[a:b][m].sum())
        r = g / c if c > 1e-12 else (np.inf if g > 0 else 0.0)
        if r > best_r + 1e-12:
            best, best_r = float(o), r
    return best


def drive_steps(trip: StepTrip, new_trip, budget_kwh: float, min_speed_ms: float = 0.0, guard: bool = True,
                window=None) -> dict:
    """Drive ``trip`` step by step as the replay executes a per-segment x: the first x·L metres of
    each traversal electric (L: the metres driven in it), a step electric when it starts inside
    the head or ends in the next traversal's head (the controller's one-step look-ahead; that
    traversal is decided then, with the energy left then), petrol while the speed at the last
    step is under ``min_speed_ms`` (:func:`pipeline.vehicle.electric_now`), and the replay's
    guard (petrol for the rest once the energy used plus the largest step so far reaches the
    budget). ``new_trip`` as for :func:`drive`; ``window``: ``(trip, a, b, x, L) -> start (m)`` of
    the electric stretch in the traversal of steps a..b-1 instead of its head (:func:`best_window`;
    no look-ahead switching then)."""
    seg, n = trip.seg, len(trip.seg)
    starts = [i for i in range(n) if seg[i] is not None and (i == 0 or seg[i] != seg[i - 1])]
    span = {a: b for a, b in zip(starts, [*starts[1:], n])}
    length = {a: float(sum(trip.dist[a:b][[s == seg[a] for s in seg[a:b]]])) for a, b in span.items()}
    decide = new_trip()
    prefix: list[str] = []
    x_of: dict[int, float] = {}
    start: dict[int, float] = {}
    used = expo = big = 0.0
    spent = cut = False

    def ask(a: int) -> float:
        if a not in x_of:
            if not prefix or prefix[-1] != seg[a]:
                prefix.append(seg[a])
            left = budget_kwh - used
            x = min(max(float(decide(seg[a], prefix, left, trip.hour)), 0.0), 1.0) if left > 0 else 0.0
            x_of[a] = 0.0 if x * length[a] < MIN_EV_M else x
        return x_of[a]

    cur, into = None, 0.0
    nxt_of = dict(zip(starts, [*starts[1:], None]))
    for i in range(n):
        if i in span:
            cur, into = i, 0.0
        ev = False
        if cur is not None and seg[i] == seg[cur]:
            x = ask(cur)
            o = 0.0
            if window is not None and 0.0 < x < 1.0:
                o = start.setdefault(cur, window(trip, cur, span[cur], x, length[cur]))
            ev = o - 1e-9 <= into < o + x * length[cur] - 1e-9
            nxt = nxt_of[cur]
            if window is None and not ev and nxt == i + 1 and into + trip.dist[i] >= length[cur] - 1e-9:
                ev = ask(nxt) > 0  # the step ends in the next traversal's head: switched one step early
        if guard and not spent and used + big >= budget_kwh:  # as the replay: checked before every step
            spent = cut = True
        ev = ev and not spent and electric_now(True, trip.speed[i - 1] if i else None, min_speed_ms)
        step_e = trip.base[i] + (trip.cost[i] if ev else 0.0)
        big = max(big, step_e)
        used += step_e
        expo += (trip.gain[i] if ev else 0.0)
        into += trip.dist[i]
    return {"energy_used_kwh": used, "exposure_nox_density": trip.expo_p - expo,
            "overrun_kwh": max(0.0, used - budget_kwh), "guard_cut": cut}


def per_traversal_bound(trip: StepTrip, budget_kwh: float, min_speed_ms: float = 0.0) -> dict:
    """The exact optimum with one electric share per traversal on the steps (true route, realised
    energies and exhaust), its traversals driven under the speed rule: a traversal's cost and gain
    are those of its steps the rule leaves electric (the previous step at ``min_speed_ms`` or
    more). With 0 it is :data:`bench.bench_policy_lab`'s ``hindsight_per_segment`` on steps; the
    difference is how much the rule lifts the ceiling of any per-segment policy."""
    seg = trip.seg
    trav = np.cumsum([s is not None and (i == 0 or s != seg[i - 1]) for i, s in enumerate(seg)]) - 1
    on = np.array([s is not None for s in seg])
    prev = np.concatenate([[np.inf], trip.speed[:-1]])
    keep = on & (prev >= min_speed_ms)
    n = int(trav[on].max()) + 1 if on.any() else 0
    cost = np.bincount(trav[keep], weights=trip.cost[keep], minlength=n)
    gain = np.bincount(trav[keep], weights=trip.gain[keep], minlength=n)
    base = float(trip.base.sum())
    x = hs.knapsack_x(cost, gain, budget_kwh - base)
    return {"energy_used_kwh": base + float(cost @ x), "exposure_nox_density": trip.expo_p - float(gain @ x),
            "overrun_kwh": 0.0, "guard_cut": False}
