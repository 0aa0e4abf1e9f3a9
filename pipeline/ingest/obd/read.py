"""Polled OBD-II logs decoded with a PID table (e.g. the Prius Gen III table).

Log: a CSV with a header naming ``time`` (ISO-8601 or epoch), ``header`` (the ECU asked,
e.g. ``7E2``), ``pid`` (mode + PID in hex, e.g. ``2198`` or ``015B``) and either ``data``
(the data bytes only, ``A`` first) or ``response`` (the whole positive response, which must
start with the echo ``mode+0x40, PID``), bytes in hex with or without spaces.

PID table: CSV ``Name, ShortName, ModeAndPID, Equation, Min Value, Max Value, Units,
Header``; several rows may share one request (each reads its own bytes of the response).
Equations go through :mod:`pipeline.ingest.obd.pid_expr`; a table row whose equation is refused
is reported (``pids_refused``) and not used. Without a table, a few standard SAE J1979 mode
01 PIDs are known.

Every decoded value goes to ``obd_values``; the mapped quantities also go onto the 1 Hz
grid in ``can_signals`` (source ``obd``). A log row is quarantined when its time, header,
PID or bytes are unreadable, the response is negative or too short, or a value falls outside
the table's range; rows asking a PID the table does not know are counted
(``rows_unknown_pid``), as CAN counts unknown ids. When only some values of a response fail,
the row is quarantined (the reason names the failed values) and its good values are kept.
"""

from __future__ import annotations

import csv
import io
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path


from pipeline.errors import InputFileError, KerbError
from pipeline.ingest.obd.pid_expr import Equation, EquationError, compile_equation
from pipeline.ingest.signals import QUANTITIES
from pipeline.ingest.textio import norm_name

#: Polls are slower than CAN broadcasts: hold a value this long on the grid.
OBD_MAX_GAP_S = 5.0


@dataclass(frozen=True)
class PidDef:
    """One row of a PID table."""

    name: str
    short: str
    mode_pid: str
    equation: Equation
    vmin: float | None
    vmax: float | None
    unit: str
    header: str | None


#: SAE J1979 mode 01 PIDs known without a table (any ECU header).
STANDARD_PIDS = [
    ("Engine RPM", "RPM", "010C", "(A * 256 + B) / 4", 0, 16383.75, "rpm"),
    ("Vehicle speed", "Speed", "010D", "A", 0, 255, "km/h"),
    ("Calculated engine load", "Load", "0104", "A * 100 / 255", 0, 100, "%"),
    ("Engine coolant temperature", "Coolant", "0105", "A - 40", -40, 215, "C"),
    ("Hybrid battery pack remaining life", "HV SOC", "015B", "A * 100 / 255", 0, 100, "%"),
    ("Engine fuel rate", "Fuel rate", "015E", "(A * 256 + B) / 20", 0, 3276.75, "L/h"),
]
STANDARD_MAP = {"rpm": "RPM", "speed_kmh": "Speed", "soc_pct": "HV SOC", "fuel_rate_lph": "Fuel rate"}
#: Quantities in a Prius Gen III style table (header:ShortName); used where the table has them.
PRIUS_MAP = {"soc_pct": "7E2:SoC", "hv_current_a": "7E2:Bty Curr", "hv_voltage_v": "7E2:VLB",
             "rpm": "7E0:RPM", "speed_kmh": "7E0:MPH"}

_HEX = re.compile(r"^[0-9A-Fa-f]*$")


class PidTable:
    """PID definitions by (header, mode+PID); ``refused`` lists rows whose equation was refused."""

    def __init__(self, defs: list[PidDef], refused: list[tuple[int, str, str]] | None = None):
        self.by_key: dict[tuple[str | None, str], list[PidDef]] = {}
        for d in defs:
            self.by_key.setdefault((d.header, d.mode_pid), []).append(d)
        self.refused = refused or []
        self.defs = defs

    def lookup(self, header: str, mode_pid: str) -> list[PidDef]:
        return self.by_key.get((header, mode_pid)) or self.by_key.get((None, mode_pid)) or []

    def find(self, ref: str) -> PidDef | None:
        """``"HEADER:ShortName"`` or ``"ShortName"`` (or the long Name) -> definition."""
        header, _, short = ref.rpartition(":")
        for d in self.defs:
            if (d.short == short or d.name == short) and (not header or d.header == header.upper()):
                return d
        return None


def _num(s) -> float | None:
    try:
        return float(s)
    except (TypeError, ValueError):
        return None


def standard_table() -> PidTable:
    """The built-in SAE J1979 PIDs."""
    return PidTable([PidDef(n, s, p, compile_equation(e), lo, hi, u, None) for n, s, p, e, lo, hi, u in STANDARD_PIDS])


def load_pid_table(path) -> PidTable:
    """Read a PID table CSV; refused equations are kept aside with the reason.

    Raises
    ------
    KerbError
        Missing file, or no ModeAndPID/Equation columns.
    """
    try:
        text = Path(path).read_text(encoding="utf-8-sig", errors="replace")
    except FileNotFoundError:
        raise InputFileError(path, "file not found") from None
    rows = list(csv.reader(io.StringIO(text)))
    if not rows:
        raise InputFileError(path, "empty PID table")
    head = [norm_name(h) for h in rows[0]]
    need = {"modeandpid": "ModeAndPID", "equation": "Equation"}
    missing = [v for k, v in need.items() if k not in head]
    if missing:
        raise InputFileError(path, f"PID table has no column {', '.join(missing)} (header {rows[0]})")
    ix = {k: head.index(k) for k in ("name", "shortname", "modeandpid", "equation", "minvalue", "maxvalue",
                                      "units", "header") if k in head}

    def get(r, k):
        return r[ix[k]].strip() if k in ix and ix[k] < len(r) else ""

    defs, refused = [], []
    for n, r in enumerate(rows[1:], start=2):
        if not r or all(not c.strip() for c in r):
            continue
        mode_pid = get(r, "modeandpid").upper()
        short = get(r, "shortname") or get(r, "name") or mode_pid
        try:
            eq = compile_equation(get(r, "equation"))
        except EquationError as e:
            refused.append((n, short, str(e)))
            continue
        lo, hi = _num(get(r, "minvalue")), _num(get(r, "maxvalue"))
        if lo is not None and hi is not None and lo >= hi:
            lo = hi = None  # "0, 0" marks codes/texts with no range
        defs.append(PidDef(get(r, "name") or short, short, mode_pid, eq, lo, hi, get(r, "units"),
                           get(r, "header").upper() or None))
    return PidTable(defs, refused)


def quantity_map(table: PidTable, signals=None, standard: bool = False) -> dict[str, PidDef]:
    """Which PID gives which can_signals quantity: ``[obd]`` of a TOML map, else the defaults."""
    if signals is not None:
        try:
            doc = tomllib.loads(Path(signals).read_text(encoding="utf-8"))
        except (OSError, tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
            raise InputFileError(signals, f"not a readable TOML signal map: {e}") from None
        refs = doc.get("obd")
        if not isinstance(refs, dict):
            raise InputFileError(signals, "no [obd] table (quantity = \"HEADER:ShortName\")")
        out = {}
        for q, ref in refs.items():
            if q not in QUANTITIES:
                raise InputFileError(signals, f"[obd] unknown quantity {q!r}")
            d = table.find(str(ref))
            if d is None:
                raise InputFileError(signals, f"[obd] {q} = {ref!r}: no such PID in the table")
            out[q] = d
        return out
    defaults = STANDARD_MAP if standard else PRIUS_MAP
    return {q: d for q, ref in defaults.items() if (d := table.find(ref)) is not None}


_LOG_COLUMNS = {
    "time": ("time", "timestamp", "t", "unixtime", "datetime"),
    "header": ("header", "ecu", "tx", "canid", "txheader", "ecuheader"),
    "pid": ("pid", "modepid", "modeandpid", "command", "request"),
    "data": ("data", "bytes", "databytes"),
    "response": ("response", "reply", "rx"),
}


def log_columns(header: list[str], name) -> tuple[dict[str, int], bool]:
    """Positions of a polled log's columns (role -> index) and whether it holds whole responses.

    Raises
    ------
    InputFileError
        No time, header, pid and data (or response) column.
    """
    norm = [norm_name(h) for h in header]
    pos = {}
    for role, names in _LOG_COLUMNS.items():
        for n in names:
            if n in norm:
                pos[role] = norm.index(n)
                break
    if not all(r in pos for r in ("time", "header", "pid")) or not ("data" in pos or "response" in pos):
        raise InputFileError(name, f"OBD log needs time, header, pid and data (or response) columns; header {header}")
    return pos, "data" not in pos


def parse_bytes(s: str) -> bytes | None:
    """The data bytes of a hex response (spaces and ``:`` allowed); None when not whole hex bytes."""
    h = s.replace(" ", "").replace(":", "")
    if len(h) % 2 or not _HEX.match(h):
        return None
    return bytes.fromhex(h)


def decode_response(table: PidTable, header: str, mode_pid: str, payload: bytes, full: bool):
    """Decode one polled response: every table row of that request reads its own bytes.

    Returns
    -------
    (values, failures) : (list of (PidDef, float) or None, list of str)
        ``values`` None with no failures: the table does not know the PID. A value that
        cannot be computed or is outside the table's range is a failure; the others are kept.
    """
    defs = table.lookup(header, mode_pid)
    if not defs:
        return None, []
    if full:
        req = bytes.fromhex(mode_pid)
        if payload[:1] == b"\x7f":
            nrc = payload[2] if len(payload) > 2 else None
            return None, [f"negative response to {mode_pid}" + (f" (NRC 0x{nrc:02X})" if nrc is not None else "")]
        echo = bytes([(req[0] + 0x40) & 0xFF]) + req[1:]
        if payload[:len(echo)] != echo:
            return None, [f"response does not echo {mode_pid} (expected {echo.hex(' ').upper()})"]
        payload = payload[len(echo):]
    out, failures = [], []
    for d in defs:
        try:
            v = d.equation(payload)
        except EquationError as e:
            failures.append(f"{d.short}: {e}")
            continue
        if d.vmin is not None and d.vmax is not None and not (d.vmin <= v <= d.vmax):
            failures.append(f"{d.short} = {v:g} {d.unit} outside the table range {d.vmin:g}..{d.vmax:g}")
            continue
        out.append((d, v))
    return out, failures
