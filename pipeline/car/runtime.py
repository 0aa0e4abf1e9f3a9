"""The car's decision loop state: where it is, what it drove, what it may still spend.

:class:`CarRuntime` takes events one at a time — a GPS fix (:meth:`on_fix`, answered with a
decision), a battery reading (:meth:`on_energy`) and the clock (:meth:`tick`, answered when the
GPS has gone stale) — and keeps the trip state:

* ignition: a new trip begins after ``ignition_gap_s`` without a fix or ``standstill_s``
  standing still (kerb's own trip split uses the same 5 minutes);
* the driven prefix (segments since ignition, with those passed between two fixes; a head the
  filter took back — A, B, A; A, B, C with no way from B to C; a segment reached and left by no
  way of the section — is not kept), the energy used since the trip began (battery counter minus
  its value at ignition) and the trip budget from the export;
* the plan's fraction of each segment, decided once per segment and trip, with the energy left
  at that moment — as validation's replay does (:mod:`pipeline.validate.replay`): the first
  ``x·L`` metres of a segment electric (none when that is under :data:`MIN_EV_M`), the rest
  petrol, and each segment that may come next decided one step before its boundary, the switch
  to electric then too (:class:`pipeline.sumo.phev.ModeController`'s rule: EV when anything
  reachable within the next step is driven electric). A look-ahead answer holds for the entry
  from the segment it was asked on; entered by another way, the segment is asked again.
  :mod:`pipeline.car.agreement` checks all of this against the replay's own decisions. Below
  the export's ``ev_min_speed_ms`` (standing, creeping) an electric stretch is driven petrol
  (reason ``standing``, :func:`pipeline.vehicle.electric_now`), as the replay does.

Safety. ``hybrid`` (the factory behaviour) whenever the runtime cannot vouch for ``ev``: no
usable export, no energy reading or a stale one, a stale or implausible fix, a place off the
plan, and once the energy left would not cover the largest step's energy of the trip so far
(the budget guard: the runtime's own decisions never take the trip past its budget by more
than the energy of a step larger than any seen before). An exception inside the runtime is
caught and answered ``hybrid`` with reason ``internal_error``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

from pipeline.car.matcher import MatchStep, OnlineMatcher
from pipeline.car.policy import Policy
from pipeline.car.streams import Fix
from pipeline.vehicle import electric_now

#: Car's strongest acceleration for the look-ahead (m/s², as ModeController).
MAX_ACCEL = 3.0
#: An electric head shorter than this is not driven electric (m; validation's replay drops it too).
MIN_EV_M = 0.5


@dataclass
class RuntimeConfig:
    """Thresholds of the runtime (seconds unless named)."""

    stale_gps_s: float = 10.0
    stale_energy_s: float = 10.0
    ignition_gap_s: float = 300.0
    standstill_s: float = 300.0
    standstill_ms: float = 0.5
    step_s: float = 1.0          # the look-ahead step (the stream's nominal fix interval)
    sigma_m: float = 7.0
    radius_m: float = 50.0
    lag: int = 5
    trace: bool = False          # a decision also lists the segment decisions adopted on its fix (``asked``)


class CarRuntime:
    """One car's loop state.

    Parameters
    ----------
    policy : Policy or None
        None when the export could not be loaded (every answer is ``hybrid``, ``invalid_export``).
    config : RuntimeConfig, optional
    energy_source : bool
        Whether a battery stream was given at all (no stream: ``no_energy``).
    energy_missing : str
        Non-empty when the battery stream cannot carry energy (``no_battery_signal``).
    error : str
        Why the policy is None (echoed as ``detail``).
    """

    def __init__(self, policy: Policy | None, config: RuntimeConfig | None = None, energy_source: bool = True,
                 energy_missing: str = "", error: str = ""):
        self.policy = policy
        self.cfg = config or RuntimeConfig()
        self.energy_source = energy_source
        self.energy_missing = energy_missing
        self.error = error
        self.matcher = (OnlineMatcher(policy.geometry, sigma_m=self.cfg.sigma_m, radius_m=self.cfg.radius_m,
                                      lag=self.cfg.lag) if policy is not None else None)
        self.trip = 0
        self.last_fix_t: float | None = None
        self.last_step: MatchStep | None = None
        self.energy_now: float | None = None
        self.energy_t: float | None = None
        self._new_trip(None)

    # -- trip state ----------------------------------------------------------------------
    def _new_trip(self, t: float | None) -> None:
        self.trip += 1 if t is not None else 0
        self.prefix: list[str] = []
        self.decided: dict[str, float] = {}
        self.peeked: dict[str, tuple] = {}   # seg -> (asked from, x, energy left, t, prefix length)
        self._tail_linked = False            # the prefix's last segment was reached from the one before
        self.baseline: float | None = self.energy_now
        self.used_at_fix: float | None = None
        self.max_step_kwh = 0.0
        self.spent = False
        self.still_since: float | None = None
        self._stale_said = False
        self._asked: list[list] = []
        if self.matcher is not None:
            self.matcher.reset()

    def used_kwh(self) -> float | None:
        """Energy used since the trip began (None when no reading yet)."""
        if self.energy_now is None or self.baseline is None:
            return None
        return self.energy_now - self.baseline

    def on_energy(self, t: float, used_kwh: float | None, speed_ms: float | None = None) -> None:
        """A battery reading: the cumulative energy counter (kWh) at ``t``."""
        if used_kwh is None or not math.isfinite(used_kwh):
            return
        self.energy_now, self.energy_t = float(used_kwh), float(t)
        if self.baseline is None:
            self.baseline = self.energy_now

    # -- events --------------------------------------------------------------------------
    def tick(self, t: float) -> dict | None:
        """The clock: a ``stale_gps`` decision once the last fix is older than the threshold."""
        if self.last_fix_t is None or self._stale_said or t - self.last_fix_t <= self.cfg.stale_gps_s:
            return None
        self._stale_said = True
        return self._out(self.last_fix_t + self.cfg.stale_gps_s, None, None, "hybrid", "stale_gps")

    def on_fix(self, fix: Fix) -> dict:
        """A GPS fix: the decision for now."""
        try:
            return self._on_fix(fix)
        except Exception as e:  # the car must get an answer: factory behaviour, say why
            return self._out(fix.t, None, None, "hybrid", "internal_error", f"{type(e).__name__}: {e}")

    def _on_fix(self, fix: Fix) -> dict:
        cfg = self.cfg
        t = fix.t
        if self.last_fix_t is not None and t <= self.last_fix_t - 1e-6:
            return self._out(t, None, None, "hybrid", "gps_time_backwards")
        if self.last_fix_t is None or t - self.last_fix_t > cfg.ignition_gap_s:
            self._new_trip(t)
        elif fix.speed_ms is not None and fix.speed_ms < cfg.standstill_ms:
            if self.still_since is None:
                self.still_since = t
            elif t - self.still_since > cfg.standstill_s:
                self._new_trip(t)
        else:
            self.still_since = None
        self.last_fix_t = t
        self._stale_said = False
        if fix.energy_used_kwh is not None:
            self.on_energy(t, fix.energy_used_kwh)
        used = self.used_kwh()
        if used is not None:
            if self.used_at_fix is not None:
                self.max_step_kwh = max(self.max_step_kwh, used - self.used_at_fix)
            self.used_at_fix = used
        if self.policy is None:
            return self._out(t, None, None, "hybrid", "invalid_export", self.error)
        geo = self.policy.geometry
        step = self.matcher.step(t, *geo.to_local(fix.lat, fix.lon))
        self.last_step = step
        if step.segment is None:
            return self._out(t, None, None, "hybrid", "gps_outlier" if step.status == "outlier" else "off_plan")
        seg = geo.ids[step.segment]
        passed = self._extend_prefix(seg, step.segment) if not self.prefix or self.prefix[-1] != seg else ()
        if not self.policy.covers(seg):
            return self._out(t, seg, None, "hybrid", "off_plan")
        left = self._left()
        if isinstance(left, str):
            return self._out(t, seg, self.decided.get(seg), "hybrid", left)
        hour = time.gmtime(t).tm_hour
        for k in passed:  # segments passed between two fixes get their decision too (the record)
            if self.policy.covers(self.prefix[k]):
                self._x(t, self.prefix[k], left, hour, self.prefix[:k + 1])
        x = self._x(t, seg, left, hour)
        if self.spent or left - self.max_step_kwh <= 0.0:
            self.spent = True  # as validation's guard: petrol for the rest of the trip
            return self._out(t, seg, x, "hybrid", "budget_spent")
        L = geo.length[step.segment]
        v = fix.speed_ms if fix.speed_ms is not None else 0.0
        reach = (v + MAX_ACCEL * cfg.step_s) * cfg.step_s
        ahead = False
        if L - step.along_m <= reach:
            # Whatever may come next within the step is decided now, one step before the boundary,
            # as validation's controller does (also while this segment is electric: the decision
            # then uses the energy left at this moment, as there).
            for nxt in geo.succ[step.segment]:
                nid = geo.ids[nxt]
                if self.policy.covers(nid) and self._peek(t, nid, seg, left, hour) > 0.0:
                    ahead = True
        planned = step.along_m < x * L
        if (planned or ahead) and not electric_now(True, fix.speed_ms, self.policy.ev_min_speed_ms):
            return self._out(t, seg, x, "hybrid", "standing")  # the export's rule: petrol while standing
        if planned:
            return self._out(t, seg, x, "ev", "plan")
        if ahead:
            return self._out(t, seg, x, "ev", "lookahead")
        return self._out(t, seg, x, "hybrid", "plan")

    def _left(self) -> float | str:
        """Energy left of the trip budget, or the reason it is not known."""
        if not self.energy_source:
            return "no_energy"
        if self.energy_missing:
            return "no_battery_signal"
        if self.policy.budget_kwh is None:
            return "no_budget"
        used = self.used_kwh()
        if used is None:
            return "no_battery_signal"
        if self.energy_t is not None and self.last_fix_t - self.energy_t > self.cfg.stale_energy_s:
            return "stale_energy"
        return self.policy.budget_kwh - used

    def _extend_prefix(self, seg: str, i: int) -> range:
        """Add the head ``seg`` (index ``i``) to the driven prefix; the positions of the segments
        passed between the two fixes, added with it."""
        geo, prefix = self.policy.geometry, self.prefix
        last = geo.index.get(prefix[-1]) if prefix else None
        gap = self.matcher.path(last, i) if last is not None else None
        if gap is None and prefix and not self._tail_linked:
            # The last segment was reached by no way of the section and is left by none: it was
            # a wrong guess (the car came onto the plan, or set off, beside it), not driven.
            prefix.pop()
            last = geo.index.get(prefix[-1]) if prefix else None
            gap = self.matcher.path(last, i) if last is not None else None
            if prefix and prefix[-1] == seg:
                return range(0)
        if gap is None and len(prefix) >= 2:
            before = geo.index.get(prefix[-2])
            back = [] if prefix[-2] == seg else (self.matcher.path(before, i) if before is not None else None)
            if back is not None:
                # The head went A -> B -> C with no way from B to C but one from A (or C = A):
                # B was a wrong guess (a successor not taken), not a segment driven.
                prefix.pop()
                if prefix[-1] == seg:
                    return range(0)
                gap = back
        n = len(prefix)
        self._tail_linked = gap is not None
        # Segments passed between two fixes are driven too (the trip-aware plan walks them).
        prefix.extend(geo.ids[j] for j in gap or ())
        prefix.append(seg)
        return range(n, len(prefix) - 1)

    def _x(self, t: float, seg: str, left: float, hour: int, prefix: list[str] | None = None) -> float:
        """The plan's fraction of ``seg``, the last of ``prefix`` (default: the driven prefix):
        decided once per segment and trip — the look-ahead's answer when it was asked from the
        segment the car came from, else asked now."""
        x = self.decided.get(seg)
        if x is None:
            prefix = self.prefix if prefix is None else prefix
            p = self.peeked.get(seg)
            if p is not None and len(prefix) >= 2 and p[0] == prefix[-2] and p[4] == len(prefix) - 1:
                x, asked = p[1], p
            else:
                x = self._fraction(seg, self.policy.decide(seg, max(left, 0.0), hour, prefix))
                asked = (None, x, left, t, len(prefix))
            self.decided[seg] = x
            if self.cfg.trace:
                self._asked.append([seg, round(x, 6), round(asked[2], 6), asked[3], asked[0] is not None,
                                    list(prefix)])
        return x

    def _peek(self, t: float, seg: str, came: str, left: float, hour: int) -> float:
        """The fraction ``seg`` will get when entered from ``came`` (the look-ahead), asked once
        per (segment, predecessor) and kept for that entry only: a successor the car does not
        take is asked again if it is entered later by another way."""
        x = self.decided.get(seg)
        if x is not None:  # driven before on this trip: its decision holds
            return x
        p = self.peeked.get(seg)
        if p is None or p[0] != came or p[4] != len(self.prefix):
            x = self._fraction(seg, self.policy.peek(seg, max(left, 0.0), hour, self.prefix))
            p = self.peeked[seg] = (came, x, left, t, len(self.prefix))
        return p[1]

    def _fraction(self, seg: str, x: float) -> float:
        """x, or 0 when its electric head is shorter than :data:`MIN_EV_M` (as validation's replay:
        not worth a switch)."""
        geo = self.policy.geometry
        i = geo.index.get(seg)
        return 0.0 if i is not None and x * geo.length[i] < MIN_EV_M else x

    def _out(self, t: float, seg: str | None, x: float | None, mode: str, reason: str, detail: str = "") -> dict:
        left = None
        if self.policy is not None and self.policy.budget_kwh is not None:
            used = self.used_kwh()
            left = None if used is None else round(self.policy.budget_kwh - used, 6)
        out = {"t": round(t, 3), "segment_id": seg, "x": None if x is None else round(x, 6), "mode": mode,
               "energy_left_kwh": left, "reason": reason}
        if detail:
            out["detail"] = detail
        if self._asked:
            out["asked"], self._asked = self._asked, []
        return out
