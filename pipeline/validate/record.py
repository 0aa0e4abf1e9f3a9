"""The car's own streams of validation's ``shipped`` runs, written for ``kerb vehicle run``.

``kerb validate --record-streams DIR`` drives every held-out trip under the shipped policy in
SUMO (:mod:`pipeline.validate.replay`); :class:`StreamRecorder` receives each finished run
(``replay_runs(on_run=...)``) and writes, per trip, what the car's GPS receiver and battery
management would have sent during that very drive, and what the replay decided:

* ``<trip>.nmea`` — ``$GPGGA`` + ``$GPRMC`` at 1 Hz: the position libsumo reported at each
  simulation step (lon/lat via ``convertGeo``), the speed, and the course over ground (the
  bearing from the previous fix, as a receiver derives it);
* ``<trip>.energy.csv`` — ``t,energy_used_kwh``: the replay's battery draw since the car set
  off (:class:`pipeline.simulate.drive.Battery`, SUMO's electricity output step by step), one
  row at the start and one per step (the car's plain ``--energy`` feed);
* ``<trip>.replay.json`` — the replay's shipped decisions (segment, x, energy left, time; the
  ones ``Run.decisions`` keeps), the per-second mode the replay drove (EV or not) and the trip's
  energy used, budget and hour.

Clock: the stream of a trip starts at the held-out trip's own start time (``t_start``, UTC), so
the hour the car reads from the GPS clock is the hour the replay planned with; replay times
are shifted by the same offset.

Beside them: ``shipped.kerb`` — the very file the replay loaded, signed with the key in
``DIR/keys`` (made on first use; the signature covers the header only, the payload is the
replay's, byte for byte) — and ``manifest.json`` listing the trips.
"""

from __future__ import annotations

import calendar
import json
import math
import shutil
from pathlib import Path

import pandas as pd

from pipeline.car.streams import nmea_lines
from pipeline.errors import KerbError
from pipeline.geometry import haversine_m
from pipeline.keys import KEY_NAME, PUB_NAME, init_keys, load_private_key

#: Strategy whose runs are recorded (the file the car loads).
STRATEGY = "shipped"
EXPORT_NAME = "shipped.kerb"


def signing_key(out_dir: Path):
    """The recording's signing key (``DIR/keys``, created on first use) and its public key's path."""
    keys = out_dir / "keys"
    if not (keys / KEY_NAME).exists():
        init_keys(keys)
    return load_private_key(keys / KEY_NAME), keys / PUB_NAME


def _bearing(lat0: float, lon0: float, lat1: float, lon1: float) -> float:
    """Initial great-circle bearing (degrees from north) from point 0 to point 1."""
    p0, p1, dl = math.radians(lat0), math.radians(lat1), math.radians(lon1 - lon0)
    y = math.sin(dl) * math.cos(p1)
    x = math.cos(p0) * math.sin(p1) - math.sin(p0) * math.cos(p1) * math.cos(dl)
    return math.degrees(math.atan2(y, x)) % 360.0


def _unix(t) -> float | None:
    if t is None:
        return None
    if isinstance(t, (int, float)):
        return float(t)
    ts = pd.Timestamp(t)
    return (ts.tz_localize("UTC") if ts.tzinfo is None else ts).timestamp()


def _safe(trip_id: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in str(trip_id))


class StreamRecorder:
    """Writes the streams of every ``shipped`` run it is given (see the module docstring).

    Parameters
    ----------
    out_dir : path
        Created when missing.
    budget_kwh : float
        The replay's trip budget (written to every trip's record).
    trips : mapping of trip id -> HeldOutTrip
        The held-out trips (their start times give the streams' clock); route replays and other
        strategies are not recorded.
    """

    def __init__(self, out_dir, budget_kwh: float, trips: dict):
        self.dir = Path(out_dir)
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise KerbError(f"--record-streams {out_dir}: cannot create the folder ({e.strerror or e})") from None
        self.budget = float(budget_kwh)
        self.trips = dict(trips)
        self.recorded: list[dict] = []
        self.export: Path | None = None
        self.public_key: Path | None = None

    def keep_export(self, path: Path, public_key: Path) -> None:
        """Copy the (signed) file the replay loads next to the streams."""
        self.export = self.dir / EXPORT_NAME
        shutil.copyfile(path, self.export)
        self.public_key = public_key

    def on_run(self, run) -> None:
        """A finished :class:`pipeline.validate.replay.Run` (the replay's ``on_run``)."""
        trip = self.trips.get(run.trip_id)
        if run.strategy != STRATEGY or trip is None or run.error or run.steps is None or not len(run.steps):
            return
        steps = run.steps.sort_values("t")
        t_sim = steps["t"].to_numpy(float)
        # The run began one step before its first recorded step (the first decision is made then).
        start = min([t_sim[0] - 1.0] + [float(d["t"]) for d in run.decisions])
        base = _unix(trip.t_start)
        if base is None:  # no start time: a day at the trip's hour (the car reads the hour off the clock)
            base = float(calendar.timegm((2026, 1, 1, int(run.hour), 0, 0)))
        shift = base - start
        name = _safe(run.trip_id)
        used = steps["elec_wh"].to_numpy(float).cumsum() / 1000.0
        lat, lon, spd = steps["lat"].to_numpy(float), steps["lon"].to_numpy(float), steps["speed_ms"].to_numpy(float)
        ev = steps["ev"].to_numpy(bool)
        fixes, energy, modes = [], [f"{base:.3f},0.0"], []
        heading, last_sec, prev = 0.0, None, None
        for i, t in enumerate(t_sim):
            energy.append(f"{t + shift:.3f},{used[i]:.9f}")
            sec = math.floor(t + shift)
            if sec == last_sec:  # 1 Hz: the first step of every second
                continue
            last_sec = sec
            if prev is not None and haversine_m(lat[prev], lon[prev], lat[i], lon[i]) > 0.5:
                heading = _bearing(lat[prev], lon[prev], lat[i], lon[i])
            prev = i
            fixes.append((t + shift, float(lat[i]), float(lon[i]), float(spd[i]), heading))
            modes.append([round(t + shift, 3), bool(ev[i]), round(float(spd[i]), 2)])
        (self.dir / f"{name}.nmea").write_text("".join(nmea_lines(fixes)))
        (self.dir / f"{name}.energy.csv").write_text("t,energy_used_kwh\n" + "\n".join(energy) + "\n")
        decisions = [{"segment_id": d["segment_id"], "x": float(d["x"]), "energy_left_kwh": float(d["energy_left_kwh"]),
                      "t": float(d["t"]) + shift} for d in run.decisions]
        rec = {"trip_id": run.trip_id, "hour": int(run.hour), "budget_kwh": self.budget, "t_start": base,
               "energy_used_kwh": float(used[-1]), "arrived": bool(run.arrived), "guard_cut": bool(run.guard_cut),
               "guard_cut_t": None if run.guard_cut_t is None else float(run.guard_cut_t) + shift,
               "fixes": len(fixes), "decisions": decisions, "modes": modes}
        (self.dir / f"{name}.replay.json").write_text(json.dumps(rec, separators=(",", ":")) + "\n")
        self.recorded.append({"trip_id": run.trip_id, "name": name, "fixes": len(fixes),
                              "decisions": len(decisions), "energy_used_kwh": rec["energy_used_kwh"]})

    def finish(self) -> dict:
        """Write ``manifest.json``; the facts ``kerb validate`` reports."""
        facts = {"dir": str(self.dir), "export": str(self.export) if self.export else None,
                 "public_key": str(self.public_key) if self.public_key else None, "budget_kwh": self.budget,
                 "trips": self.recorded}
        (self.dir / "manifest.json").write_text(json.dumps(facts, indent=1) + "\n")
        return {**facts, "trips": len(self.recorded)}
