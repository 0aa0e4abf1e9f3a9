"""Running SUMO: paths of the programs, run options, the libsumo :class:`Simulation`, batch runs.

libsumo holds one simulation per process; :class:`Simulation` refuses to start a second one
while the first is open. SUMO's own XML outputs start with a comment naming the date and
options; :func:`strip_xml_header_comment` removes it so outputs are byte-identical per seed.
"""

from __future__ import annotations

import os
import re
import subprocess
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from pipeline.errors import KerbError

_open: list["Simulation"] = []


def sumo_home() -> Path:
    """SUMO_HOME of the ``eclipse-sumo`` wheel (or the environment's SUMO_HOME)."""
    try:
        import sumo  # the eclipse-sumo wheel

        return Path(sumo.SUMO_HOME)
    except ImportError:  # pragma: no cover - the wheel is a pinned dependency
        home = os.environ.get("SUMO_HOME")
        if not home:
            raise KerbError("SUMO not found: install eclipse-sumo or set SUMO_HOME") from None
        return Path(home)


def sumo_binary(name: str = "sumo") -> Path:
    """Path of a SUMO program (``sumo``, ``netconvert``, ``duarouter`` ...)."""
    p = sumo_home() / "bin" / name
    if not p.exists():
        raise KerbError(f"SUMO program {name!r} not found under {sumo_home() / 'bin'}")
    return p


def strip_xml_header_comment(path: str | os.PathLike) -> None:
    """Remove SUMO's leading ``<!-- generated on DATE ... -->`` comment in place.

    The comment holds the wall-clock date and absolute paths, so without this two runs with the
    same seed would not give byte-identical files.
    """
    p = Path(path)
    text = p.read_text()
    text = re.sub(r"^(<\?xml[^>]*\?>\s*)?<!--.*?-->\s*", lambda m: m.group(1) or "", text, count=1, flags=re.S)
    p.write_text(text)


def write_edgedata_additional(path: Path, output: Path, period_s: float = 3600.0,
                              begin_s: float = 0.0, persons: bool = True, data_id: str = "kerb") -> Path:
    """Write an additional file asking SUMO for ``edgeData`` per edge and period.

    Parameters
    ----------
    path : Path
        The additional file to write.
    output : Path
        Where SUMO writes the edgeData XML.
    period_s : float
        Aggregation interval (3600 s = per hour).
    persons : bool
        ``detectPersons="walk"``: count walking persons instead of vehicles.
    """
    detect = ' detectPersons="walk"' if persons else ""
    path.write_text(
        "<additional>\n"
        f'    <edgeData id="{data_id}" file="{output}" period="{period_s:g}" begin="{begin_s:g}"'
        f' excludeEmpty="true"{detect}/>\n'
        "</additional>\n"
    )
    return path


@dataclass
class SumoOptions:
    """Options of one SUMO run.

    Attributes
    ----------
    step_length : float
        Seconds per simulation step.
    seed : int
        SUMO's random seed (driver imperfection, departures): same seed, same run.
    emissions : bool
        Equip every vehicle with the emissions device (``--device.emissions.probability 1``).
    additional : list of Path
        Additional files (edgeData definitions, vTypes ...).
    routes : list of Path
        Route files (persons, background traffic).
    pedestrian_model : str
        ``nonInteracting`` is fast and enough for counting; ``striping`` models crowding.
    time_to_teleport : float
        SUMO's jam teleport; -1 disables.
    max_signal_cycle_s : float or None
        Signals whose program cycle is longer are switched off (libsumo runs only; see
        :func:`switch_off_long_signal_cycles`).
    extra : list of str
        Further command-line options.
    """

    step_length: float = 1.0
    seed: int = 0
    emissions: bool = True
    additional: list[Path] = field(default_factory=list)
    routes: list[Path] = field(default_factory=list)
    pedestrian_model: str = "nonInteracting"
    time_to_teleport: float = 300.0
    begin: float = 0.0
    end: float | None = None
    max_signal_cycle_s: float | None = 150.0
    extra: list[str] = field(default_factory=list)

    def args(self, net: Path) -> list[str]:
        """The SUMO command line (without the program name)."""
        a = [
            "-n", str(net),
            "--xml-validation", "never",
            "--step-length", f"{self.step_length:g}",
            "--seed", str(int(self.seed)),
            "--begin", f"{self.begin:g}",
            "--pedestrian.model", self.pedestrian_model,
            "--time-to-teleport", f"{self.time_to_teleport:g}",
            "--no-step-log", "true",
            "--no-warnings", "true",
            "--duration-log.disable", "true",
        ]
        if self.end is not None:
            a += ["--end", f"{self.end:g}"]
        if self.emissions:
            a += ["--device.emissions.probability", "1"]
        if self.additional:
            a += ["--additional-files", ",".join(str(p) for p in self.additional)]
        if self.routes:
            a += ["--route-files", ",".join(str(p) for p in self.routes)]
        return a + list(self.extra)


def run_sumo(net: str | os.PathLike, options: SumoOptions) -> None:
    """Run the ``sumo`` program to completion in a subprocess (no TraCI control needed).

    Used for batch runs (pedestrians) so that the process's single libsumo slot stays free.

    Raises
    ------
    KerbError
        When SUMO exits with an error (its first error line is included).
    """
    cmd = [str(sumo_binary("sumo"))] + options.args(Path(net))
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        err = next((ln for ln in (r.stderr + r.stdout).splitlines() if "rror" in ln), r.stderr.strip()[:200])
        raise KerbError(f"sumo failed on {net}: {err}")


class Simulation:
    """A libsumo simulation on a SUMO net (context manager).

    Parameters
    ----------
    net : path
        The ``.net.xml`` (e.g. from ``network_meta.sumo_net``).
    options : SumoOptions, optional

    Examples
    --------
    >>> with Simulation(net, SumoOptions(seed=1)) as sim:   # doctest: +SKIP
    ...     vt = add_phev_type()
    ...     sim.add_vehicle("car", edges, vt)
    ...     while sim.has_vehicle("car"):
    ...         sim.step()
    """

    def __init__(self, net: str | os.PathLike, options: SumoOptions | None = None):
        self.net = Path(net)
        if not self.net.exists():
            raise KerbError(f"{self.net}: SUMO net not found (run `kerb network build` first)")
        self.options = options or SumoOptions()
        self.traci = None

    def start(self) -> "Simulation":
        """Start libsumo (one simulation per process)."""
        if _open:
            raise KerbError("a SUMO simulation is already running in this process (libsumo allows one)")
        # libsumo: loaded only where a simulation runs (one per process)
        import libsumo

        try:
            libsumo.start(["sumo"] + self.options.args(self.net))
        except libsumo.TraCIException as e:  # bad net or option
            raise KerbError(f"{self.net}: SUMO could not start: {e}") from None
        self.traci = libsumo
        _open.append(self)
        self.signals_off: list[str] = []
        if self.options.max_signal_cycle_s is not None:
            self.signals_off = switch_off_long_signal_cycles(self.options.max_signal_cycle_s)
        return self

    def close(self) -> None:
        """Stop the simulation (SUMO flushes its outputs)."""
        if self.traci is not None:
            self.traci.close()
            self.traci = None
            _open.remove(self)

    def __enter__(self) -> "Simulation":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def time(self) -> float:
        """Current simulation time (s)."""
        return self.traci.simulation.getTime()

    @property
    def step_length(self) -> float:
        return self.options.step_length

    def step(self) -> None:
        """Advance one step."""
        self.traci.simulationStep()

    def find_route(self, from_edge: str, to_edge: str, vtype: str = "DEFAULT_VEHTYPE") -> tuple[list[str], float]:
        """Fastest route between two edges: (edge ids, length m); empty when unreachable."""
        r = self.traci.simulation.findRoute(from_edge, to_edge, vtype)
        return list(r.edges), float(r.length)

    def add_vehicle(self, veh_id: str, edges: Sequence[str], type_id: str, depart: str = "now",
                    depart_pos: str = "base", arrival_pos: str = "max", emission_class: str | None = None) -> None:
        """Insert a vehicle on a fixed route (edges must be connected).

        Raises
        ------
        KerbError
            When SUMO rejects the route (edges unknown or not connected).
        """
        t = self.traci
        rid = f"{veh_id}__route"
        try:
            t.route.add(rid, list(edges))
            t.vehicle.add(veh_id, rid, typeID=type_id, depart=depart, departPos=depart_pos,
                          departSpeed="0", departLane="best", arrivalPos=arrival_pos)
        except t.TraCIException as e:
            raise KerbError(f"SUMO rejected route for {veh_id} ({edges[0]} -> {edges[-1]}): {e}") from None
        if emission_class is not None:
            t.vehicle.setEmissionClass(veh_id, emission_class)

    def has_vehicle(self, veh_id: str) -> bool:
        """True while the vehicle is in the network (or waiting to be inserted)."""
        t = self.traci
        return veh_id in t.vehicle.getIDList() or veh_id in t.simulation.getPendingVehicles()

    def lon_lat(self, x: float, y: float) -> tuple[float, float]:
        """Net coordinates to WGS84 (lon, lat)."""
        return self.traci.simulation.convertGeo(x, y)


def switch_off_long_signal_cycles(max_cycle_s: float = 150.0) -> list[str]:
    """Switch off traffic lights whose cycle exceeds ``max_cycle_s`` in the running simulation.

    netconvert's ``--tls.join`` can merge a cluster of signals into one program that serves each
    approach in turn (cycles of 240-344 s on the Helsinki and Dublin extracts, against ~90 s for
    ordinary signals), so a car waits up to five minutes at red. Such a junction is run
    unsignalised (priority rules) instead.

    Returns
    -------
    list of str
        Ids of the signals switched off.
    """
    # libsumo: loaded only where a simulation runs (one per process)
    import libsumo as t

    off = []
    for tl in t.trafficlight.getIDList():
        prog = t.trafficlight.getProgram(tl)
        logic = next((lg for lg in t.trafficlight.getAllProgramLogics(tl) if lg.programID == prog), None)
        if logic is not None and sum(p.duration for p in logic.phases) > max_cycle_s:
            t.trafficlight.setProgram(tl, "off")
            off.append(tl)
    return off
