"""``kerb.toml``: what one nightly batch reads, plans and writes.

The file is parsed with :mod:`tomllib` and checked key by key; every problem is a
:class:`~pipeline.errors.KerbError` naming the file and the key at fault
(``kerb.toml: vehicles[1].inbox: folder 'x' does not exist``). Relative paths are taken
relative to the folder holding the config file, so a config travels with its data.

Layout (see ``kerb.example.toml`` at the repository root)::

    [network]
    osm = "city.osm.pbf"          # .osm / .osm.gz / .osm.bz2 / .osm.pbf
    max_segment_m = 100.0

    [[vehicles]]
    id = "car1"
    inbox = ["inbox/car1"]        # one folder or a list
    gps = ["*.csv", "*.gpx"]      # globs inside the inbox folder(s), per kind
    can = ["*.log", "*.log.gz"]
    obd = []
    dbc = "kerb_phev.dbc"         # required when can globs are given
    signals = "kerb_phev_signals.toml"

    [[density]]
    path = "peds/*.xml"           # glob; SUMO edgeData XML, footfall CSV, segment_id,hour,persons
    locations = "counters.csv"    # optional (footfall layout)

    [[density]]
    osm = true                    # no counters: the OpenStreetMap proxy (or osm = "other.osm.pbf")

    [plan]
    problems = ["expected"]       # expected | robust | flow
    budget_kwh = 0.22             # budget used by validation (default: budget_share x battery_kwh)
    battery_kwh = 4.4             # usable pack (2015 Prius Plug-in)
    budget_share = 0.05           # the paper's 5 % of the pack
    energy_statistic = "mean"     # mean | max

    [validate]
    trips = 3                     # sample size; 0 = skip
    report = "reports"

    [export]
    folder = "exports"
    key = "keys/kerb-signing.key" # optional: sign the exports (kerb keys init); the car refuses unsigned files
    valid_days = 30               # expiry of each export on the car

    [ingest]
    max_decompressed_mb = 2048    # per-file cap on the bytes read after decompression
"""

from __future__ import annotations

import glob as _glob
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from pipeline.errors import KerbError
from pipeline.network.osm import MIN_SEGMENT_M
from pipeline.safeio import UnsafePathError, check_id, read_small

#: Input kinds a vehicle inbox may hold, in ingest order (CAN after GPS: trips come from GPS).
KINDS = ("gps", "can", "obd")
PROBLEMS = ("expected", "robust", "flow")
STATISTICS = ("mean", "max")
#: The paper's battery (2015 Prius Plug-in, kWh) and budget share: 5 % of 4.4 kWh = 0.22 kWh.
DEFAULT_BATTERY_KWH = 4.4
DEFAULT_BUDGET_SHARE = 0.05
#: A kerb.toml is a few kB; anything over this is not one.
MAX_CONFIG_BYTES = 1024 * 1024


@dataclass(frozen=True)
class VehicleInbox:
    """One vehicle's inbox: folders and the file globs per kind."""

    vehicle_id: str
    folders: tuple[Path, ...]
    globs: dict[str, tuple[str, ...]]
    dbc: Path | None = None
    signals: Path | None = None
    pids: Path | None = None

    def files(self, kind: str) -> list[Path]:
        """Files of ``kind`` now in the inbox, sorted by path (deterministic order)."""
        out: set[Path] = set()
        for folder in self.folders:
            for pattern in self.globs.get(kind, ()):
                for p in _glob.glob(str(folder / pattern), recursive=True):
                    if os.path.isfile(p):
                        out.add(Path(p))
        return sorted(out)


@dataclass(frozen=True)
class DensitySource:
    """Pedestrian counts: a glob of files and, for the footfall layout, counter locations; or
    the OpenStreetMap proxy (``osm``: the OSM file its places are read from)."""

    pattern: str
    locations: Path | None = None
    osm: Path | None = None

    def files(self) -> list[Path]:
        """Matching files, sorted (the OSM file for the proxy)."""
        if self.osm is not None:
            return [self.osm] if self.osm.is_file() else []
        return sorted(Path(p) for p in _glob.glob(self.pattern, recursive=True) if os.path.isfile(p))


@dataclass(frozen=True)
class NightlyConfig:
    """A parsed and checked ``kerb.toml``."""

    path: Path
    osm: Path
    max_segment_m: float
    vehicles: tuple[VehicleInbox, ...]
    density: tuple[DensitySource, ...]
    problems: tuple[str, ...]
    budget_kwh: float
    energy_statistic: str
    validate_trips: int
    report_dir: Path
    export_dir: Path
    build_sumo: bool = True
    export_key: Path | None = None
    export_valid_days: float = 30.0
    max_decompressed_bytes: int | None = None
    extra: dict = field(default_factory=dict)

    def vehicle(self, vehicle_id: str) -> VehicleInbox:
        """The inbox of ``vehicle_id``."""
        for v in self.vehicles:
            if v.vehicle_id == vehicle_id:
                return v
        raise KerbError(f"{self.path}: no vehicle '{vehicle_id}' in [[vehicles]]")


class _Reader:
    """Typed access to one TOML table, naming ``file: key`` in every error."""

    def __init__(self, cfg_path: Path, table: dict, where: str):
        self.cfg_path, self.table, self.where = cfg_path, table, where
        self.base = cfg_path.parent

    def _err(self, key: str, what: str) -> KerbError:
        return KerbError(f"{self.cfg_path}: {self.where}{'.' if self.where else ''}{key}: {what}")

    def get(self, key: str, kind: type | tuple, default=..., ):
        if key not in self.table:
            if default is ...:
                raise self._err(key, "missing (required)")
            return default
        v = self.table[key]
        kinds = kind if isinstance(kind, tuple) else (kind,)
        if isinstance(v, bool) and bool not in kinds:
            raise self._err(key, f"expected {'/'.join(k.__name__ for k in kinds)}, got a boolean")
        if not isinstance(v, kinds):
            raise self._err(key, f"expected {'/'.join(k.__name__ for k in kinds)}, got {type(v).__name__} {v!r}")
        return v

    def number(self, key: str, default=..., lo: float | None = None, positive: bool = False) -> float:
        v = self.get(key, (int, float), default)
        if v is None:
            return v
        v = float(v)
        if v != v or v in (float("inf"), float("-inf")):
            raise self._err(key, f"must be a finite number, got {v}")
        if positive and v <= 0:
            raise self._err(key, f"must be > 0, got {v}")
        if lo is not None and v < lo:
            raise self._err(key, f"must be >= {lo}, got {v}")
        return v

    def strings(self, key: str, default=...) -> tuple[str, ...]:
        v = self.get(key, (str, list), default)
        if isinstance(v, str):
            v = [v]
        for i, s in enumerate(v):
            if not isinstance(s, str) or not s:
                raise self._err(f"{key}[{i}]", f"expected a non-empty string, got {s!r}")
        return tuple(v)

    def path(self, key: str, default=..., must_exist: str | None = "file") -> Path | None:
        v = self.get(key, str, default)
        if v is None:
            return None
        p = Path(v).expanduser()
        p = p if p.is_absolute() else self.base / p
        if must_exist == "file" and not p.is_file():
            raise self._err(key, f"file '{v}' does not exist ({p})")
        if must_exist == "dir" and not p.is_dir():
            raise self._err(key, f"folder '{v}' does not exist ({p})")
        return p

    def unknown(self, allowed: set[str]) -> None:
        for k in self.table:
            if k not in allowed:
                raise self._err(k, f"unknown key (allowed: {', '.join(sorted(allowed))})")


def _table(r: _Reader, key: str) -> dict:
    v = r.table.get(key, {})
    if not isinstance(v, dict):
        raise r._err(key, f"expected a table [{key}], got {type(v).__name__}")
    return v


def _vehicle(cfg_path: Path, t, i: int) -> VehicleInbox:
    where = f"vehicles[{i}]"
    if not isinstance(t, dict):
        raise KerbError(f"{cfg_path}: {where}: expected a table [[vehicles]], got {type(t).__name__}")
    r = _Reader(cfg_path, t, where)
    r.unknown({"id", "inbox", *KINDS, "dbc", "signals", "pids"})
    vid = r.get("id", str).strip()
    if not vid:
        raise r._err("id", "must not be empty")

    try:
        check_id(vid, "id")
    except UnsafePathError as e:
        raise r._err("id", str(e)) from None
    folders = []
    for j, f in enumerate(r.strings("inbox")):
        p = Path(f).expanduser()
        p = p if p.is_absolute() else cfg_path.parent / p
        if not p.is_dir():
            raise r._err(f"inbox[{j}]", f"folder '{f}' does not exist ({p})")
        folders.append(p)
    globs = {k: r.strings(k, default=()) for k in KINDS}
    if not any(globs.values()):
        raise r._err("gps", "no file globs given for any of gps / can / obd")
    dbc = r.path("dbc", default=None)
    signals = r.path("signals", default=None)
    if globs["can"] and dbc is None:
        raise r._err("dbc", "required when can globs are given")
    return VehicleInbox(vid, tuple(folders), globs, dbc, signals, r.path("pids", default=None))


def load_config(path: str | os.PathLike) -> NightlyConfig:
    """Parse and check a ``kerb.toml``.

    Parameters
    ----------
    path : path
        The config file.

    Returns
    -------
    NightlyConfig

    Raises
    ------
    KerbError
        Missing file, TOML syntax error, or a key that is missing, of the wrong type, out of
        range, or pointing at a file/folder that does not exist (the message names the key).
    """
    cfg_path = Path(path)
    if not os.path.lexists(cfg_path):
        raise KerbError(f"{cfg_path}: config file not found (copy kerb.example.toml to start)")
    try:  # a regular file of bounded size: /dev/zero or a FIFO is refused unread
        raw = tomllib.loads(read_small(cfg_path, MAX_CONFIG_BYTES, "config file").decode("utf-8"))
    except UnicodeDecodeError as e:
        raise KerbError(f"{cfg_path}: cannot read config: {e}") from None
    except tomllib.TOMLDecodeError as e:
        raise KerbError(f"{cfg_path}: not valid TOML: {e}") from None
    top = _Reader(cfg_path, raw, "")
    top.unknown({"network", "vehicles", "density", "plan", "validate", "export", "ingest"})

    net = _Reader(cfg_path, _table(top, "network"), "network")
    net.unknown({"osm", "max_segment_m", "build_sumo"})
    osm = net.path("osm")
    max_seg = net.number("max_segment_m", default=100.0, positive=True)

    if max_seg < MIN_SEGMENT_M:
        raise net._err("max_segment_m", f"must be at least {MIN_SEGMENT_M:g} m, got {max_seg:g}")
    build_sumo = net.get("build_sumo", bool, default=True)

    vt = raw.get("vehicles")
    if not isinstance(vt, list) or not vt:
        raise KerbError(f"{cfg_path}: vehicles: missing (at least one [[vehicles]] table with id and inbox)")
    vehicles = tuple(_vehicle(cfg_path, t, i) for i, t in enumerate(vt))
    ids = [v.vehicle_id for v in vehicles]
    dup = sorted({x for x in ids if ids.count(x) > 1})
    if dup:
        raise KerbError(f"{cfg_path}: vehicles: id '{dup[0]}' appears more than once")

    dt = raw.get("density", [])
    if isinstance(dt, dict):
        dt = [dt]
    if not isinstance(dt, list):
        raise KerbError(f"{cfg_path}: density: expected [[density]] tables, got {type(dt).__name__}")
    density = []
    for i, t in enumerate(dt):
        if not isinstance(t, dict):
            raise KerbError(f"{cfg_path}: density[{i}]: expected a table, got {type(t).__name__}")
        r = _Reader(cfg_path, t, f"density[{i}]")
        r.unknown({"path", "locations", "osm"})
        if "osm" in t:
            # The OSM proxy: osm = true (the network's own OSM file) or osm = "other.osm.pbf".
            v = r.get("osm", (bool, str))
            if "path" in t or "locations" in t:
                raise r._err("osm", "the OSM proxy takes no path/locations (one [[density]] table per source)")
            if v is False:
                continue
            src = osm if v is True else r.path("osm")
            density.append(DensitySource(str(src), None, src))
            continue
        pat = r.get("path", str)
        pat = pat if os.path.isabs(pat) else str(cfg_path.parent / pat)
        if not _glob.has_magic(pat) and os.path.isdir(pat):  # a missing file is a warning of the batch
            raise r._err("path", f"'{r.table['path']}' is a folder, not a file or a glob ({pat})")
        density.append(DensitySource(pat, r.path("locations", default=None)))

    plan = _Reader(cfg_path, _table(top, "plan"), "plan")
    plan.unknown({"problems", "budget_kwh", "battery_kwh", "budget_share", "energy_statistic"})
    problems = plan.strings("problems", default=("expected",))
    for i, p in enumerate(problems):
        if p not in PROBLEMS:
            raise plan._err(f"problems[{i}]", f"unknown problem '{p}' (one of {', '.join(PROBLEMS)})")
    # The paper's budget: 5 % of the 4.4 kWh pack = 0.22 kWh, or a share of the configured pack.
    battery = plan.number("battery_kwh", default=DEFAULT_BATTERY_KWH, positive=True)
    share = plan.number("budget_share", default=None, positive=True)
    if share is not None and share > 1:
        raise plan._err("budget_share", f"a share of the pack is at most 1, got {share}")
    if share is not None and "budget_kwh" in plan.table:
        raise plan._err("budget_share", "give budget_kwh or budget_share, not both")
    budget = plan.number("budget_kwh", default=round(battery * (share or DEFAULT_BUDGET_SHARE), 6), lo=0.0)
    stat = plan.get("energy_statistic", str, default="mean")
    if stat not in STATISTICS:
        raise plan._err("energy_statistic", f"unknown statistic '{stat}' (one of {', '.join(STATISTICS)})")

    val = _Reader(cfg_path, _table(top, "validate"), "validate")
    val.unknown({"trips", "report"})
    trips = val.get("trips", int, default=3)
    if trips < 0:
        raise val._err("trips", f"must be >= 0, got {trips}")
    report = val.path("report", default="reports", must_exist=None)

    exp = _Reader(cfg_path, _table(top, "export"), "export")
    exp.unknown({"folder", "key", "valid_days"})
    export_dir = exp.path("folder", default="exports", must_exist=None)
    for key, p in (("folder", export_dir), ("report", report)):
        if p.exists() and not p.is_dir():
            raise (exp if key == "folder" else val)._err(key, f"'{p}' exists and is not a folder")
    export_key = exp.path("key", default=None)
    valid_days = exp.number("valid_days", default=30.0, positive=True)
    if valid_days > 3660:
        raise exp._err("valid_days", f"must be <= 3660, got {valid_days}")

    ing = _Reader(cfg_path, _table(top, "ingest"), "ingest")
    ing.unknown({"max_decompressed_mb"})
    cap_mb = ing.number("max_decompressed_mb", default=2048.0, positive=True)

    return NightlyConfig(cfg_path, osm, max_seg, vehicles, tuple(density), tuple(dict.fromkeys(problems)),
                         budget, stat, trips, report, export_dir, build_sumo, export_key, valid_days,
                         int(cap_mb * 1024 * 1024))
