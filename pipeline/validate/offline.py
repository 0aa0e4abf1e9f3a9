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

What the composition leaves out (so it ranks policies, the replay confirms them): the electric
idling of a stop and the head-first execution (the head of a segment after a junction holds more
than its share of the NOx).
"""

from __future__ import annotations

from dataclasses import dataclass

import pandas as pd

from pipeline.validate import hindsight as hs
from pipeline.validate.metrics import hindsight_share, reductions
from pipeline.validate.strategies import Context, decide_fraction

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
