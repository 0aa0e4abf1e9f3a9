"""Wiring: an export and stream names -> a runtime and its event sources (the CLI and tests use it).

Nothing here can stop the car from getting answers: an export that cannot be loaded gives a
runtime with no policy (every answer ``hybrid``/``invalid_export``), a battery source that
cannot be opened or has no battery signal gives ``no_battery_signal``. Only the GPS source is
required — without positions there is nothing to answer.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field

from pipeline.car.energy import CanEnergy, Reading, feed_readings
from pipeline.car.obd import ObdEnergy
from pipeline.car.policy import PolicyError, load_policy
from pipeline.car.runtime import CarRuntime, RuntimeConfig
from pipeline.car.streams import Fix, StreamStats, is_live, open_lines, read_fixes


@dataclass
class Session:
    """A runtime with its streams, ready for :func:`pipeline.car.loop.run`."""

    runtime: CarRuntime
    fixes: Iterable[Fix]
    readings: Iterable[Reading] | None
    live: bool
    gps_stats: StreamStats
    warnings: list[str] = field(default_factory=list)
    can: CanEnergy | None = None
    obd: ObdEnergy | None = None


def open_session(export, gps: str, *, public_key=None, state=None, can: str | None = None, dbc=None,
                 signals=None, energy: str | None = None, obd: str | None = None, pids=None,
                 budget_kwh: float | None = None,
                 config: RuntimeConfig | None = None, gps_lines: Iterable[str] | None = None,
                 can_lines: Iterable[str] | None = None) -> Session:
    """Load the export and open the streams.

    Parameters
    ----------
    export : path
    gps : str
        ``-``, a file, a FIFO, a serial device or a pyserial URL (ignored when ``gps_lines``).
    can, dbc, signals : optional
        A candump source with its DBC and signal map.
    energy : str, optional
        A plain ``t,energy_used_kwh`` feed instead of CAN.
    obd, pids : optional
        A polled OBD-II log (the layout ``kerb ingest obd`` reads) and its PID table, instead
        of CAN (``signals`` may name the PIDs in an ``[obd]`` table).
    budget_kwh : float, optional
        The trip budget, overriding the export's (see :func:`pipeline.car.policy.load_policy`).
    gps_lines, can_lines : iterable of str, optional
        Already-open line sources (tests, an embedding host).

    Raises
    ------
    pipeline.car.streams.SourceError
        The GPS source cannot be opened.
    """
    warnings: list[str] = []
    try:
        policy, error = load_policy(export, public_key, state, budget_kwh), ""
    except PolicyError as e:
        policy, error = None, str(e)
        warnings.append(f"export refused, every decision is hybrid: {error}")
    live = gps_lines is None and is_live(gps)
    stats = StreamStats()
    fixes = read_fixes(gps_lines if gps_lines is not None else open_lines(gps), stats)
    readings: Iterator[Reading] | None = None
    can_energy = obd_energy = None
    missing, source = "", bool(can or can_lines is not None or energy or obd)
    battery_live = False
    if can or can_lines is not None:
        def open_can():
            if dbc is None:
                raise ValueError("--can needs --dbc")
            owner = CanEnergy(dbc, signals, speed=False)  # the runtime takes speed from the GPS
            lines = can_lines if can_lines is not None else open_lines(can)
            return owner, owner.readings(lines), can_lines is None and is_live(can)

        can_energy, readings, battery_live, missing = _battery("the CAN stream", open_can, warnings)
    elif obd:
        def open_obd():
            if pids is None:
                raise ValueError("--obd needs --pids")
            owner = ObdEnergy(pids, signals)
            return owner, owner.readings(open_lines(obd), obd), is_live(obd)

        obd_energy, readings, battery_live, missing = _battery("the OBD log", open_obd, warnings)
    elif energy:
        _, readings, battery_live, missing = _battery(
            "the energy feed", lambda: (None, feed_readings(open_lines(energy)), is_live(energy)), warnings)
    live = live or battery_live
    rt = CarRuntime(policy, config, energy_source=source, energy_missing=missing, error=error)
    if not source:
        fixes = _energy_from_fixes(fixes, rt)
    return Session(rt, fixes, readings, live, stats, warnings, can_energy, obd_energy)


def _battery(what: str, opener: Callable[[], tuple], warnings: list[str]):
    """Open one battery source: ``(owner, readings, live, missing)``; ``missing`` says why it
    carries no energy (the owner's own reason, or the error that stopped it opening), and is
    also added to ``warnings`` — the car then gets answers, every one of them hybrid."""
    try:
        owner, readings, live = opener()
        missing = getattr(owner, "missing", "") or ""
    except Exception as e:  # a bad DBC/map/PID table/source: no energy, the answers stay hybrid
        owner, readings, live = None, None, False
        missing = str(e).splitlines()[0] if str(e) else type(e).__name__
    if missing:
        warnings.append(f"no battery energy from {what} ({missing}): every decision is hybrid")
    return owner, readings, live, missing


def _energy_from_fixes(fixes: Iterable[Fix], rt: CarRuntime) -> Iterator[Fix]:
    """A GPS CSV with an ``energy_used_kwh`` column is its own energy feed."""
    for f in fixes:
        if f.energy_used_kwh is not None:
            rt.energy_source = True
        yield f
