"""The runtime's decisions against validation's shipped decisions on the same drive.

``kerb validate --record-streams DIR`` writes, per held-out trip, the car's streams of the
replay's ``shipped`` run and the decisions the replay made (:mod:`pipeline.validate.record`).
:func:`run_recorded` feeds one trip's streams through the runtime exactly as
``kerb vehicle run FILE --public-key PUB --gps T.nmea --energy T.energy.csv --trace`` does;
:func:`compare_trip` lines the runtime's decisions up with the replay's, segment by segment.

Per replay decision (segment S, x, energy left, time t_r) the runtime's decision is its first
plan answer for S on that trip (``asked`` in the trace), at time t_a with its own energy left;
the matching lag is t_a − t_r. A segment the runtime located but the plan does not cover, or
never decided, counts as x = 0 (it drove S hybrid). Every disagreement (|Δx| > 1e-6) goes to
one cause, tried in this order with the file itself (:class:`pipeline.vehicle.VehicleSchedule`):

* ``wrong_segment`` — the runtime never decided S (it was elsewhere), or its answer is not what
  the file gives on the replay's prefix with the runtime's own energy and hour (so the segments
  it believed driven differ);
* ``other`` (hour) — the runtime's clock hour differs from the trip hour the replay planned with;
* ``lag`` — the same decision, later: the file on the replay's prefix with the replay's own
  battery at t_a gives the runtime's x;
* ``energy`` — same segment and prefix, but the energy left differs (the 1 Hz energy feed
  against the replay's battery);
* ``other`` — none of these.

Energy. The replay's own use against the budget (its overruns), the runtime's ``ev`` answers
with no energy left, and two estimates on the replay's drive with the runtime's modes (a second
the runtime drove electric costs the replay's draw then, or the trip's mean electric draw where
the replay was in petrol): open loop (:func:`_energy_under_runtime`, the runtime reading the
replay's battery) and closed loop (:func:`closed_loop`, the runtime reading what it spent itself,
so its re-planning and budget guard act on it).
"""

from __future__ import annotations

import bisect
import csv
import json
import math
import time
from pathlib import Path

from pipeline.car.loop import run
from pipeline.car.policy import load_policy
from pipeline.car.runtime import MIN_EV_M, CarRuntime, RuntimeConfig
from pipeline.car.session import open_session
from pipeline.car.streams import read_fixes

#: |Δx| at or below this is the same decision (the decision stream rounds x to 6 digits).
EXACT = 1e-6
CLOSE = 0.05
CAUSES = ("lag", "wrong_segment", "energy", "other")


def run_recorded(export, public_key, nmea, energy, budget_kwh: float | None = None) -> list[dict]:
    """The runtime's decision lines for one recorded trip (the wiring of ``kerb vehicle run``
    with ``--trace``)."""
    s = open_session(export, str(nmea), public_key=public_key, energy=str(energy), budget_kwh=budget_kwh,
                     config=RuntimeConfig(trace=True))
    out: list[dict] = []
    run(s.runtime, s.fixes, s.readings, lambda line: out.append(json.loads(line)))
    return out


def read_feed(path) -> tuple[list[float], list[float]]:
    """``(times, energy_used_kwh)`` of a recorded energy feed."""
    ts, es = [], []
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            ts.append(float(row["t"]))
            es.append(float(row["energy_used_kwh"]))
    return ts, es


def _used_at(feed: tuple[list[float], list[float]], t: float) -> float:
    """The replay battery's energy used at time ``t`` (the feed's last row at or before it)."""
    i = bisect.bisect_right(feed[0], t + 1e-6) - 1
    return feed[1][i] if i >= 0 else 0.0


def _seconds(modes: list, feed) -> tuple[list[tuple], float]:
    """Per second of the recorded trip ``(mode row, next mode row, the replay's draw)``, and the
    mean draw of the seconds the replay drove electric (the price of one the runtime adds)."""
    steps = [(a, b, _used_at(feed, b[0]) - _used_at(feed, a[0])) for a, b in zip(modes, modes[1:])]
    ev = [e for _, b, e in steps if b[1]]
    return steps, (sum(ev) / len(ev) if ev else 0.0)


def _pct(v: list[float], q: float) -> float | None:
    if not v:
        return None
    s = sorted(v)
    k = (len(s) - 1) * q / 100.0
    lo = math.floor(k)
    hi = min(lo + 1, len(s) - 1)
    return s[lo] + (s[hi] - s[lo]) * (k - lo)


def compare_trip(replay: dict, lines: list[dict], schedule, feed: tuple[list[float], list[float]]) -> dict:
    """Segment-by-segment comparison of one trip (see the module docstring).

    Parameters
    ----------
    replay : dict
        The trip's ``<trip>.replay.json``.
    lines : list of dict
        The runtime's decision lines (with ``asked``, i.e. ``--trace``).
    schedule : pipeline.car.policy.Policy
        The export both used, as the runtime reads it.
    feed : (list, list)
        The recorded energy feed (:func:`read_feed`): the replay's battery at any time.

    Returns
    -------
    dict
        ``rows`` (one per replay decision), counts, lags and the energy facts.
    """
    budget, hour_r = float(replay["budget_kwh"]), int(replay["hour"])
    asks: dict[str, tuple] = {}
    located: dict[str, float] = {}
    for d in lines:
        for seg, x, left, t_asked, peek, pre in d.get("asked", ()):
            asks.setdefault(seg, (float(t_asked), float(x), float(left), bool(peek), pre))
        if d.get("segment_id") is not None:
            located.setdefault(d["segment_id"], float(d["t"]))
    def replay_left(t: float) -> float:
        return budget - _used_at(feed, t)

    rows, prefix = [], []
    for d in replay["decisions"]:
        seg, x_r, left_r, t_r = d["segment_id"], float(d["x"]), float(d["energy_left_kwh"]), float(d["t"])
        if not prefix or prefix[-1] != seg:
            prefix.append(seg)
        row = {"segment_id": seg, "x_replay": x_r, "t_replay": t_r, "left_replay": left_r, "detail": None}
        a = asks.get(seg)
        if a is None:  # not decided: hybrid there (off the plan's cover, or never located)
            row.update(x_runtime=0.0, t_runtime=located.get(seg), left_runtime=None, peek=False,
                       decided=False, located=seg in located, prefix_extra=[], prefix_missing=[])
        else:
            seen_r, seen_a = set(prefix), set(a[4])
            row.update(x_runtime=a[1], t_runtime=a[0], left_runtime=a[2], peek=a[3], decided=True, located=True,
                       prefix_extra=[p for p in a[4] if p not in seen_r],
                       prefix_missing=[p for p in prefix if p not in seen_a])
        row["lag_s"] = None if row["t_runtime"] is None else row["t_runtime"] - t_r
        dx = abs(row["x_runtime"] - x_r)
        row["exact"], row["close"] = dx <= EXACT, dx <= CLOSE
        row["cause"] = None if row["exact"] else _cause(row, schedule, list(prefix), hour_r, replay_left)
        if not row["exact"] and a is not None:
            row["prefix_runtime"] = list(a[4])
        rows.append(row)
    used = float(replay["energy_used_kwh"])
    ev_dry = sum(1 for d in lines if d["mode"] == "ev" and d.get("energy_left_kwh") is not None
                 and d["energy_left_kwh"] <= 0.0)
    # Modes: the runtime's answer at fix k governs the next second, as the replay's controller
    # switching before step k+1 from the position at step k.
    rt_mode = {round(float(d["t"]), 3): d["mode"] == "ev" for d in lines if d.get("reason") != "stale_gps"}
    modes = replay.get("modes", [])
    pairs = [(rt_mode.get(round(a[0], 3)), b[1], a[2] >= 0.5) for a, b in zip(modes, modes[1:])]
    pairs = [p for p in pairs if p[0] is not None]
    est = _energy_under_runtime(modes, rt_mode, feed)
    return {"trip_id": replay["trip_id"], "rows": rows, "decisions": len(rows),
            "exact": sum(r["exact"] for r in rows), "close": sum(r["close"] for r in rows),
            "decided": sum(r["decided"] for r in rows),
            "causes": {c: sum(r["cause"] == c for r in rows) for c in CAUSES},
            "details": _count(r["detail"] for r in rows if r["detail"]),
            "lags": [r["lag_s"] for r in rows if r["decided"]],
            "lags_ev": [r["lag_s"] for r in rows if r["decided"] and r["x_replay"] > 0],
            "runtime_asks": sum(len(d.get("asked", ())) for d in lines),
            "energy_used_kwh": used, "budget_kwh": budget, "overrun": used > budget + 1e-9,
            "est_used_under_runtime_kwh": est, "est_overrun": est > budget + 1e-9,
            "ev_with_no_energy_left": ev_dry, "fixes": len(lines),
            "mode_agree": sum(a == b for a, b, _ in pairs), "mode_n": len(pairs),
            "mode_agree_moving": sum(a == b for a, b, m in pairs if m), "mode_n_moving": sum(m for *_, m in pairs)}


def _energy_under_runtime(modes: list, rt_mode: dict, feed) -> float:
    """An estimate of the trip's EV energy had the car driven the runtime's modes: each second the
    runtime said ``ev`` costs the replay's battery draw of that second where the replay drove it
    electric too, else the replay's mean draw per electric second of the trip (open loop: the
    replay's drive, the runtime's modes)."""
    steps, mean = _seconds(modes, feed)
    return sum((e if b[1] else mean) for a, b, e in steps if rt_mode.get(round(a[0], 3)))


def closed_loop(export, public_key, nmea, replay: dict, feed: tuple[list[float], list[float]],
                budget_kwh: float | None = None) -> float:
    """The trip's EV energy with the battery following the runtime's own modes (an estimate on the
    replay's drive, as :func:`_energy_under_runtime` prices a second): the runtime reads that
    energy back, so its budget guard acts on what it spent itself."""
    steps, mean = _seconds(replay["modes"], feed)
    price = {round(a[0], 3): (e if b[1] else mean) for a, b, e in steps}  # the second after each fix
    rt = CarRuntime(load_policy(export, public_key, budget_kwh=budget_kwh))
    spent, owed = 0.0, 0.0
    with open(nmea) as f:
        for fx in read_fixes(f):
            spent += owed  # the second after an "ev" answer is paid
            rt.on_energy(fx.t, spent)
            owed = price.get(round(fx.t, 3), 0.0) if rt.on_fix(fx)["mode"] == "ev" else 0.0
    return spent


def planned_x(policy, seg: str, left: float, hour: int, prefix: list[str]) -> float:
    """The runtime's fraction for ``seg`` after ``prefix`` (the file's, less a head under
    :data:`pipeline.car.runtime.MIN_EV_M`, which validation's replay drops as well)."""
    x = policy.decide(seg, max(left, 0.0), hour, prefix)
    i = policy.geometry.index.get(seg)
    return 0.0 if i is not None and x * policy.geometry.length[i] < MIN_EV_M else x


def _cause(row: dict, policy, prefix: list[str], hour_r: int, replay_left) -> str:
    """Why the runtime's x differs from the replay's (see the module docstring)."""
    if not row["decided"]:
        row["detail"] = "not_decided"
        return "wrong_segment"
    seg, t_a, x_a, left_a = row["segment_id"], row["t_runtime"], row["x_runtime"], row["left_runtime"]
    hour_a = time.gmtime(t_a).tm_hour
    if abs(planned_x(policy, seg, left_a, hour_a, prefix) - x_a) > EXACT:
        seen = [p for p in prefix if p in policy.geometry.index]
        # The replay's prefix holds segments outside the export's geometry (the car cannot know
        # them), or the runtime's own prefix differs (its guesses, or segments the replay's SUMO
        # mapping does not hold).
        same = abs(planned_x(policy, seg, left_a, hour_a, seen) - x_a) <= EXACT
        row["detail"] = "replay_prefix_outside_export" if same else "runtime_prefix"
        return "wrong_segment"
    if hour_a != hour_r:
        row["detail"] = "hour"  # the trip crossed an hour: the car reads the clock, the replay keeps the start hour
        return "other"
    if abs(t_a - row["t_replay"]) > 0.5 and abs(planned_x(policy, seg, replay_left(t_a), hour_r, prefix) - x_a) <= EXACT:
        return "lag"
    if abs(left_a - row["left_replay"]) > 1e-9:
        return "energy"
    return "other"


def _count(items) -> dict:
    out: dict = {}
    for k in items:
        out[k] = out.get(k, 0) + 1
    return out


def summarise(trips: list[dict]) -> dict:
    """Totals over trips: agreement (exact, within 0.05, within the matching lag), lag median /
    p99 / max, the split of the disagreements, overruns."""
    n = sum(t["decisions"] for t in trips)
    lags = [x for t in trips for x in t["lags"]]
    lags_ev = [x for t in trips for x in t["lags_ev"]]
    causes = {c: sum(t["causes"][c] for t in trips) for c in CAUSES}
    exact = sum(t["exact"] for t in trips)
    mode_n, moving_n = sum(t["mode_n"] for t in trips), sum(t["mode_n_moving"] for t in trips)
    return {"trips": len(trips), "decisions": n, "decided_by_runtime": sum(t["decided"] for t in trips),
            "x_equal": exact, "x_equal_share": exact / n if n else None,
            "x_within_0.05_share": sum(t["close"] for t in trips) / n if n else None,
            "x_equal_within_lag_share": (exact + causes["lag"]) / n if n else None,
            "disagreements": n - exact, "causes": causes,
            "details": _count(k for t in trips for k, v in t["details"].items() for _ in range(v)),
            "lag_s_median": _pct(lags, 50), "lag_s_p99": _pct(lags, 99), "lag_s_max": max(lags, default=None),
            "lag_s_over_0.5_share": sum(abs(x) > 0.5 for x in lags) / len(lags) if lags else None,
            # the decisions that drive electric somewhere (x > 0 in the replay)
            "lag_s_median_ev": _pct(lags_ev, 50), "lag_s_p99_ev": _pct(lags_ev, 99),
            "lag_s_over_0.5_share_ev": sum(abs(x) > 0.5 for x in lags_ev) / len(lags_ev) if lags_ev else None,
            "mode_agree_share": sum(t["mode_agree"] for t in trips) / mode_n if mode_n else None,
            # moving (>= 0.5 m/s): the rest is mostly waiting at a light in front of an electric
            # segment, which SUMO's controller already counts as within reach of it (its edge ends
            # at the stop line, metres before the OSM node the car's geometry ends at)
            "mode_agree_moving_share": sum(t["mode_agree_moving"] for t in trips) / moving_n if moving_n else None,
            "overruns": sum(t["overrun"] for t in trips),
            "closed_loop_overruns": sum(t.get("closed_loop_used_kwh", 0.0) > t["budget_kwh"] + 1e-9 for t in trips),
            "closed_loop_max_used_over_budget": max((t.get("closed_loop_used_kwh", 0.0) / t["budget_kwh"]
                                                     for t in trips), default=None),
            "est_overruns_under_runtime": sum(t["est_overrun"] for t in trips),
            "est_max_used_over_budget_under_runtime": max((t["est_used_under_runtime_kwh"] / t["budget_kwh"]
                                                           for t in trips), default=None),
            "max_used_over_budget": max((t["energy_used_kwh"] / t["budget_kwh"] for t in trips), default=None),
            "ev_with_no_energy_left": sum(t["ev_with_no_energy_left"] for t in trips)}


def compare_dir(folder, lines_of=None) -> dict:
    """Every trip recorded in ``folder`` (its ``manifest.json``) through the runtime and compared.

    Parameters
    ----------
    folder : path
        A ``kerb validate --record-streams`` folder.
    lines_of : callable, optional
        ``(export, public_key, nmea, energy, budget_kwh) -> decision lines`` (default
        :func:`run_recorded`, in-process; a benchmark may run the CLI instead).
    """
    folder = Path(folder)
    man = json.loads((folder / "manifest.json").read_text())
    export, pub = Path(man["export"]), Path(man["public_key"])
    sched = load_policy(export, pub, budget_kwh=man["budget_kwh"])
    lines_of = lines_of or run_recorded
    trips = []
    for t in man["trips"]:
        nm = t["name"]
        replay = json.loads((folder / f"{nm}.replay.json").read_text())
        lines = lines_of(export, pub, folder / f"{nm}.nmea", folder / f"{nm}.energy.csv", man["budget_kwh"])
        feed = read_feed(folder / f"{nm}.energy.csv")
        trip = compare_trip(replay, lines, sched, feed)
        trip["closed_loop_used_kwh"] = closed_loop(export, pub, folder / f"{nm}.nmea", replay, feed, man["budget_kwh"])
        trips.append(trip)
    return {"summary": summarise(trips), "trips": trips}
