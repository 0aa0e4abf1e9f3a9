"""The signal map: which DBC signal is which vehicle quantity (TOML).

```toml
[signals]
speed_kmh      = "SPEED.SPEED"
engine_running = "ENGINE_RPM.ENGINE_RUNNING"
rpm            = "ENGINE_RPM.RPM"
hv_current_a   = "BATTERY.CURRENT"
hv_voltage_v   = "BATTERY.VOLTAGE"
soc_pct        = "BATTERY.SOC"
fuel_rate_lph  = "ENGINE.FUEL_RATE"
ignition_on    = "BODY.IGNITION"

[scale]            # optional factors, e.g. -1 when the DBC counts charging current positive
hv_current_a = 1.0

[bus]              # optional
channels = ["can0"]    # only frames from these channels (a DBC describes one bus)
time_offset_s = 0.0    # added to CAN times to put them on the GPS clock
```

Every entry is checked against the DBC when loaded, so a typo is an error naming the map,
not an empty column.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from pipeline.errors import InputFileError, KerbError

#: Quantities a map may name (columns of can_signals).
QUANTITIES = ("speed_kmh", "engine_running", "rpm", "hv_current_a", "hv_voltage_v", "soc_pct",
              "fuel_rate_lph", "ignition_on")

#: Used when no map is given: the contract's example names, kept where the DBC has them.
DEFAULT_SIGNALS = {
    "speed_kmh": "SPEED.SPEED",
    "engine_running": "ENGINE_RPM.ENGINE_RUNNING",
    "rpm": "ENGINE_RPM.RPM",
    "hv_current_a": "BATTERY.CURRENT",
    "hv_voltage_v": "BATTERY.VOLTAGE",
    "soc_pct": "BATTERY.SOC",
    "fuel_rate_lph": "ENGINE.FUEL_RATE",
}


@dataclass
class SignalMap:
    """Quantity -> (message name, signal name), plus bus options."""

    signals: dict[str, tuple[str, str]]
    scale: dict[str, float] = field(default_factory=dict)
    channels: tuple[str, ...] | None = None
    time_offset_s: float = 0.0

    def by_message(self) -> dict[str, list[tuple[str, str]]]:
        """message name -> [(signal, quantity), ...]."""
        out: dict[str, list[tuple[str, str]]] = {}
        for q, (m, s) in self.signals.items():
            out.setdefault(m, []).append((s, q))
        return out


def _check(db, where: str, quantity: str, ref: str) -> tuple[str, str]:
    if not isinstance(ref, str) or "." not in ref:
        raise InputFileError(where, f"{quantity} = {ref!r}: expected \"MESSAGE.SIGNAL\"")
    msg_name, sig_name = ref.split(".", 1)
    try:
        msg = db.get_message_by_name(msg_name)
    except KeyError:
        raise InputFileError(where, f"{quantity} = {ref!r}: the DBC has no message {msg_name!r}") from None
    if sig_name not in {s.name for s in msg.signals}:
        raise InputFileError(where, f"{quantity} = {ref!r}: message {msg_name} has no signal {sig_name!r}")
    return msg_name, sig_name


def load_signal_map(path, db) -> SignalMap:
    """Read and check a signal map; without a path, the defaults that exist in the DBC.

    Parameters
    ----------
    path : path or None
    db : cantools.database.Database

    Raises
    ------
    KerbError
        Unreadable TOML, unknown quantity, or a message/signal not in the DBC.
    """
    if path is None:
        sigs = {}
        for q, ref in DEFAULT_SIGNALS.items():
            try:
                sigs[q] = _check(db, "default signal map", q, ref)
            except KerbError:
                continue
        if not sigs:
            raise KerbError("no --signals map given and the DBC has none of the default signals "
                            f"({', '.join(DEFAULT_SIGNALS.values())})")
        return SignalMap(sigs)
    where = str(path)
    try:
        doc = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputFileError(where, "file not found") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise InputFileError(where, f"not valid TOML: {e}") from None
    table = doc.get("signals")
    if not isinstance(table, dict) or not table:
        raise InputFileError(where, "no [signals] table")
    sigs = {}
    for q, ref in table.items():
        if q not in QUANTITIES:
            raise InputFileError(where, f"unknown quantity {q!r} (use {', '.join(QUANTITIES)})")
        sigs[q] = _check(db, where, q, ref)
    scale = {}
    for q, f in (doc.get("scale") or {}).items():
        if q not in sigs or not isinstance(f, (int, float)) or isinstance(f, bool):
            raise InputFileError(where, f"[scale] {q} = {f!r}: needs a number for a mapped quantity")
        scale[q] = float(f)
    bus = doc.get("bus") or {}
    channels = bus.get("channels")
    if channels is not None and (not isinstance(channels, list) or not all(isinstance(c, str) for c in channels)):
        raise InputFileError(where, "[bus] channels must be a list of strings")
    offset = bus.get("time_offset_s", 0.0)
    if not isinstance(offset, (int, float)) or isinstance(offset, bool):
        raise InputFileError(where, "[bus] time_offset_s must be a number")
    return SignalMap(sigs, scale, tuple(channels) if channels else None, float(offset))
