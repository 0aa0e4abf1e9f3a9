"""The car's decision loop state: where it is, what it drove, what it may still spend.

:class:`CarRuntime` takes events one at a time — a GPS fix (:meth:`on_fix`, answered with a
decision), a battery reading (:meth:`on_energy`) and the clock (:meth:`tick`, answered when the
GPS has gone stale) — and keeps the trip state:

* ignition: a new trip begins after ``ignition_gap_s`` without a fix or ``standstill_s``
  standing still (kerb's own trip split uses the same 5 minutes);
* the driven prefix (segments since ignition), the energy used since the trip began (battery
  counter minus its value at ignition) and the trip budget from the export;
* the plan's fraction of each segment, decided once per segment and trip, with the energy left
  at that moment — as validation's replay does (:mod:`pipeline.validate.replay`): the first
  ``x·L`` metres of a segment electric, the rest petrol, and the switch to electric one step
  before an electric segment is entered (:class:`pipeline.sumo.phev.ModeController`'s rule: EV
  when anything reachable within the next step is driven electric).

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

#: Car's strongest acceleration for the look-ahead (m/s², as ModeController).
MAX_ACCEL = 3.0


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
    trace: bool = False          # each decision also lists the plan's answers asked for it (``asked``)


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
        if not self.prefix or self.prefix[-1] != seg:
            if len(self.prefix) >= 2 and self.prefix[-2] == seg:
                # The filter's head went back (A, B, A): B was a wrong guess, not a segment driven.
                self.prefix.pop()
            else:
                last = geo.index.get(self.prefix[-1]) if self.prefix else None
                gap = self.matcher.path(last, step.segment) if last is not None else None
                # Segments passed between two fixes are driven too (the trip-aware plan walks them).
                self.prefix.extend(geo.ids[i] for i in gap or ())
                self.prefix.append(seg)
        if not self.policy.covers(seg):
            return self._out(t, seg, None, "hybrid", "off_plan")
        left = self._left()
        if isinstance(left, str):
            return self._out(t, seg, self.decided.get(seg), "hybrid", left)
        hour = time.gmtime(t).tm_hour
        x = self._x(seg, left, hour, self.prefix)
        if self.spent or left - self.max_step_kwh <= 0.0:
            self.spent = True  # as validation's guard: petrol for the rest of the trip
            return self._out(t, seg, x, "hybrid", "budget_spent")
        L = geo.length[step.segment]
        if step.along_m < x * L:
            return self._out(t, seg, x, "ev", "plan")
        v = fix.speed_ms if fix.speed_ms is not None else 0.0
        reach = (v + MAX_ACCEL * cfg.step_s) * cfg.step_s
        if L - step.along_m <= reach:
            for nxt in geo.succ[step.segment]:
                nid = geo.ids[nxt]
                if self.policy.covers(nid) and self._x(nid, left, hour, self.prefix, ahead=True) > 0.0:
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

    def _x(self, seg: str, left: float, hour: int, prefix: list[str], ahead: bool = False) -> float:
        """The plan's fraction of ``seg`` (the last of ``prefix``, or with ``ahead`` the segment
        about to follow it), asked once per segment and trip."""
        x = self.decided.get(seg)
        if x is None:
            ask = self.policy.peek if ahead else self.policy.decide
            x = ask(seg, max(left, 0.0), hour, prefix)
            self.decided[seg] = x
            if self.cfg.trace:
                self._asked.append([seg, round(x, 6), round(left, 6), ahead])
        return x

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
