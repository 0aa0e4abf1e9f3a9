"""The planned cost c_n of a segment and the floor of its threshold (:mod:`pipeline.plan.policy`).

c_n = ē_mean (``cost="max"``: ē_max) × ``cost_scale`` + ``cost_sd`` × the spread of one
traversal's EV energy (:meth:`pipeline.plan.knowledge.PlanKnowledge.spread`) + ``reserve_share``
× the realisation reserve r_n (the allowance Robust keeps, :mod:`pipeline.mine.allowance`); every
threshold is at least ``floor_share`` × r_n. Budget safety rests on none of them: the car's
runtime stops electric driving once the trip's energy is spent.

What each choice measured. A conservative c_n (ē_max + r_n, about 2.9 × ē_mean on the Dublin
core) made the DP hold energy back for the future as if a kWh were worth a
third of what it is, and spend it late wherever the car then was: on the Dublin headline
history's 50 held-out trips (``python -m bench policy_lab``) the median exposure reduction vs
None-Opt went from −15 % (ē_max + r_n, 10 Wh margin) to +33 % (ē_mean, no reserve, no margin) with
the same d_s·ē_s weight, with 0 trips over budget under the guard in both. The floor a_n >= r_n
keeps the last r_n of the budget unspent on every segment (on the headline 98.1 % of the budget
used in the lab, 93.6 % in the replay); without it the lab gives a share of the hindsight bound of
55.9 % vs 54.9 % (second history 57.9 % vs 55.1 %), still 0 trips over, but the replay overran
(:data:`FLOOR_SHARE`). A cost between ē_mean and
ē_max gave nothing on the headline (mean + k sd: with the floor k = 0.5 / 1 / 2 → 54.4 / 53.9 /
51.4 %, without it k = 0.5 / 1 → 55.7 / 55.2 %; ē_mean × 1.25 → 53.5 %; on the second history's
5 trips k = 0.5 gave 64.2 % vs 55.1 %, unconfirmed by a replay): the realised energy of
a traversal varies mostly from one pass to the next (a light red or green: 0.45–2.0 × ē_mean
between the 10th and 90th percentiles), which no per-segment cost knows in advance.
"""

from __future__ import annotations

import numpy as np

from pipeline.plan.knowledge import PlanKnowledge

#: Share of the realisation reserve counted in the planned cost c_n (see :func:`segment_costs`):
#: 0, the planned cost is what driving the segment costs on average (the guard keeps the budget).
RESERVE_SHARE = 0.0
#: Share of the realisation reserve r_n that is the floor of the segment's threshold a_n: the
#: energy the policy never spends on entering the segment. Without it (0) the lab gives more
#: (headline share of the bound 54.9 % -> 55.9 %, second history 55.1 % -> 57.9 %) and the replay
#: of the second history too (40.4 % -> 45.2 %), but there one trip overran by 1.1 Wh: a segment
#: with a stop in front (r_n 72 Wh) cost 61.5 Wh at x = 0.37, faster than the car's guard (largest
#: step so far) could stop it; 0.5 overran the same trip alike. On the headline replay 0 gave
#: 51.5 % vs 51.3 % (0 over). The floor is what keeps such a burst inside the budget: 1.
FLOOR_SHARE = 1.0
#: Whether the floor holds the wait part of the reserve (the electric idling of a stop in front,
#: :meth:`pipeline.mine.allowance.Allowance.moving`). The car drives petrol below
#: ``ev_min_speed_ms`` (standing at a light), so that idling no longer draws on the budget; the
#: export sets it from its execution rule (True when the car idles electric, ev_min_speed_ms = 0).
#: Why it matters: the wait part is 72 Wh on the second Dublin history, a third of the budget,
#: and it sits on the busiest segments (a light in front), so the floor kept the last 72-79 Wh
#: off exactly the segments the hindsight bound drives electric. ``policy_lab`` without it (the
#: head's part kept): share of the bound, headline 93.2 % -> 93.8 % (exposure −7.7 %), second
#: history 53.2 % -> 57.4 %; at step level (petrol below 1 m/s, the guard) second history
#: exposure −1.1 %, 0 trips over.
FLOOR_WAIT = True
#: Planned EV energy of a segment: ``"mean"`` (ē_mean) or ``"max"`` (ē_max).
DEFAULT_COST = "mean"
#: Standard deviations of one traversal's EV energy added to the planned cost (a cost between
#: ē_mean and ē_max: a segment whose energy varies, a light in front, is planned dearer).
COST_SD = 0.0
#: Smallest planned segment cost (kWh): a segment whose ē is 0 (regenerating downhill) would
#: otherwise be "free" (x = 1 whatever the energy left) although executing it still costs up to
#: its reserve; with a tiny cost its threshold still applies.
COST_FLOOR_KWH = 1e-6


def segment_costs(k: PlanKnowledge, segs, cost: str = DEFAULT_COST, cost_scale: float = 1.0,
                  reserve_scale: float = 1.0, reserve_share: float | None = None,
                  cost_sd: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(c_n, r_n) of ``segs``: the planned cost c_n = ē_mean (or ē_max) x ``cost_scale`` +
    ``cost_sd`` x the spread of one traversal's EV energy (:meth:`PlanKnowledge.spread`) +
    ``reserve_share`` x r_n, and the realisation reserve r_n.

    A share of the reserve in the cost makes the plan see what driving a segment electric can
    tie up beyond its mean (a long wait in front costs its idling too); a share of the reserve
    may also be the floor of the segment's threshold (``floor_share`` of :func:`pipeline.plan.policy.build_policy`)."""
    share = RESERVE_SHARE if reserve_share is None else reserve_share
    ksd = COST_SD if cost_sd is None else cost_sd
    r = np.array([k.reserve(s) for s in segs], dtype=float) * reserve_scale
    e = k.energy(segs, "max" if cost == "max" else "mean") * cost_scale
    if ksd:
        e = e + ksd * k.spread(segs)
    c = np.maximum(e + share * r, COST_FLOOR_KWH)
    return c, r


def floor_reserve(k: PlanKnowledge, segs, r: np.ndarray, reserve_scale: float = 1.0, wait: bool = FLOOR_WAIT) -> np.ndarray:
    """The reserve the threshold floor holds for ``segs``: r_n (``wait``) or r_n without the wait
    part of a stop in front (× ``reserve_scale``, as r_n)."""
    if wait:
        return r
    return np.array([k.reserve(s, wait=False) for s in segs], dtype=float) * reserve_scale
