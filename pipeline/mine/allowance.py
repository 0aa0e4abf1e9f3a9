"""How far a segment's EV energy *as executed* can exceed x·ē_max: the Robust strategy's reserve.

The planner's energy model is linear (driving a share x of segment s electric costs x·ē_s).
Replaying Dublin showed where executed energy leaves it (session 2 diagnosis, planned vs
realised energy per segment):

* **waiting in EV mode before the segment** — the mode switches one step *before* an electric
  piece, so a car standing at the stop line (or on the junction) in front of it idles
  electrically (HBEFA4 ``(El)``: ~3.2 kW of auxiliaries, 0.9 Wh per second) and that energy is
  booked on the piece before, outside every plan;
* **the head is not average** — the electric part is driven first, and the first metres of a
  segment hold the start from the junction (acceleration, the wait on the junction's internal
  lane) while the braking at its end, with regeneration, falls in the petrol tail.

Both are measured on the *training* trips (never the held-out ones) from the decoded CAN
signals over the matched traversals, per segment s:

* ``wait``: for a segment the car was seen standing in front of (any mode: waits depend on the
  signals, not on the mode), or passed fewer than ``MIN_PASSES`` times, the longest standstill
  immediately before entering *any* segment (seconds) times the idle power of the vehicle
  (median battery power while standing with the engine off); a per-segment maximum over a few
  training traversals is no bound (a held-out car waited 70 s in front of a segment whose
  training waits were half as long). A segment passed ``MIN_PASSES`` times or more without a
  stop in front gets no wait (on simulated Dublin, 3 of 2,209 held-out passes of such segments
  stopped, for at most 25 s);
* ``head_s``: the largest excess of the energy *in motion* of a head over its distance share,
  ``max_t M(a..t+1) − D(a..t)/D(a..b)·M(a..b)`` over the electric traversals of s, M the energy
  of the samples in motion (one sample further: the step that crosses the end of the head still
  runs electric); standing is left to ``wait``, so a wait is not counted twice; a segment never
  driven electric in training gets the largest ``head`` seen.

``allowance_s = wait + head_s`` bounds ``realised − x·ē_max,s`` for any x > 0 as far as the
training history reaches (like ē_max itself) and the car stands at most once between the
decision and the end of the head (a segment is at most 100 m: one junction, at its start).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.mine.energy import MAX_GAP_S, cumulative, hv_signals

#: A standstill ending this close before the entry time counts as a wait in front of the segment (s).
WAIT_GAP_S = 2.0
#: Speed below which the car stands (km/h).
STAND_KMH = 0.5
#: Training passes without a stop in front after which a segment is taken to have none.
MIN_PASSES = 3


@dataclass
class Allowance:
    """Per-segment realisation allowance (kWh) and the figures behind it."""

    per_segment: dict[str, float] = field(default_factory=dict)
    default_kwh: float = 0.0
    idle_kw: float = 0.0
    max_wait_s: float = 0.0
    max_head_kwh: float = 0.0
    #: The wait part (kWh) of the segments in ``stops`` (and of the default): idle_kw x max_wait_s.
    wait_kwh: float = 0.0
    stops: frozenset = frozenset()

    @property
    def stop_segments(self) -> int:
        """How many segments carry the wait part (counted from ``stops``, so the two cannot disagree)."""
        return len(self.stops)

    def of(self, segment: str) -> float:
        return float(self.per_segment.get(segment, self.default_kwh))

    def moving(self, segment: str) -> float:
        """The allowance without its wait (the head's part: what a car that drives petrol while
        standing can still spend beyond x·ē_max)."""
        known = segment in self.per_segment
        wait = self.wait_kwh if (segment in self.stops or not known) else 0.0
        return max(self.of(segment) - wait, 0.0)

    def facts(self) -> dict:
        v = np.array(list(self.per_segment.values()) or [0.0])
        return {"segments": len(self.per_segment), "segments_with_wait": self.stop_segments,
                "idle_kw": round(self.idle_kw, 3),
                "max_wait_s": self.max_wait_s, "max_head_kwh": round(self.max_head_kwh, 5),
                "median_kwh": round(float(np.median(v)), 5), "max_kwh": round(float(v.max()), 5)}


def realisation_allowance(con, vehicle: str, train_ids: set[str]) -> Allowance:
    """Measure :class:`Allowance` from ``vehicle``'s training traversals (see the module docstring)."""
    ms = con.execute(
        """SELECT trip_id, segment_id, epoch_us(t_enter) / 1e6 AS a, epoch_us(t_exit) / 1e6 AS b
           FROM matched_segments WHERE vehicle_id = ? AND t_enter IS NOT NULL AND t_exit IS NOT NULL
           ORDER BY trip_id, seq""", [vehicle]).df()
    ms = ms[ms["trip_id"].isin(train_ids)]
    sig = hv_signals(con, vehicle)
    if ms.empty or len(sig) < 2:
        return Allowance()
    t = sig["t"].to_numpy(float)
    p = sig["p_kw"].to_numpy(float)
    v = sig["speed_kmh"].to_numpy(float)
    ev = sig["ev"].astype("boolean").fillna(False).to_numpy(bool)
    ok = np.diff(t) <= MAX_GAP_S
    stand = np.nan_to_num(v, nan=np.inf) < STAND_KMH
    p_ok = ok & ~np.isnan(p[1:]) & ~np.isnan(p[:-1])
    moving = np.concatenate([[False], ~(stand[1:] & stand[:-1])])  # steps not spent standing
    energy = cumulative(t, np.nan_to_num(p), p_ok & moving[1:]) / 3600.0  # kWh in motion
    dist = cumulative(t, np.nan_to_num(v) / 3.6, ok)  # m
    idle = p[stand & ev & (np.nan_to_num(p) > 0)]
    idle_kw = float(np.median(idle)) if len(idle) else 0.0
    # Start time of the standstill each sample belongs to (NaN when moving).
    run_start = np.full(len(t), np.nan)
    for i in np.flatnonzero(stand):
        run_start[i] = run_start[i - 1] if i > 0 and stand[i - 1] and ok[i - 1] else t[i]
    non_ev = np.concatenate([[0], np.cumsum(~ev)])

    wait: dict[str, float] = {}   # longest standstill in front of each segment (s)
    passes: dict[str, int] = {}
    head: dict[str, float] = {}
    for seg, a, b in zip(ms["segment_id"], ms["a"].to_numpy(float), ms["b"].to_numpy(float)):
        lo = int(np.clip(np.searchsorted(t, a, "right") - 1, 0, len(t) - 1))
        hi = int(np.clip(np.searchsorted(t, b, "left"), 0, len(t) - 1))
        # the last standstill ending within WAIT_GAP_S before entry
        j = int(np.searchsorted(t, a, "right") - 1)
        w = 0.0
        while j >= 0 and t[j] >= a - WAIT_GAP_S - 1.0:
            if stand[j]:
                w = max(w, t[j] - run_start[j] + 1.0)
                break
            j -= 1
        wait[seg] = max(wait.get(seg, 0.0), w)
        passes[seg] = passes.get(seg, 0) + 1
        if hi - lo < 1 or not (non_ev[hi] - non_ev[lo] == 0) or not ok[lo:hi].all():
            continue  # not an electric traversal covered by the signals
        e = energy[lo:hi + 1] - energy[lo]
        d = dist[lo:hi + 1] - dist[lo]
        if d[-1] <= 0:
            continue
        nxt = np.append(e[1:], e[-1])  # the step that crosses the head's end is still electric
        head[seg] = max(head.get(seg, 0.0), float(np.max(nxt - d / d[-1] * e[-1])))
    max_wait = float(max(wait.values(), default=0.0))
    max_head = max(max(head.values(), default=0.0), 0.0)
    wait_kwh = idle_kw * max_wait / 3600.0
    stops = {s for s in wait if wait[s] > 0 or passes[s] < MIN_PASSES}
    per = {s: wait_kwh * (s in stops) + max(head.get(s, max_head), 0.0) for s in wait}
    return Allowance(per_segment=per, default_kwh=wait_kwh + max_head, idle_kw=idle_kw,
                     max_wait_s=max_wait, max_head_kwh=float(max_head), wait_kwh=wait_kwh,
                     stops=frozenset(stops))
