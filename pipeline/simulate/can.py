"""CAN bus model: the simulated car's frames, encoded with cantools from kerb's DBC, as candump.

Messages and rates (``data/dbc/kerb_phev.dbc``): ``SPEED`` 10 Hz, ``BATTERY`` (pack current,
voltage, SOC) 10 Hz, ``ENGINE_RPM`` (rpm, running flag) 5 Hz, ``ENGINE`` (fuel rate) 2 Hz; each
message has its own phase and a small deterministic jitter, as on a real bus.

Energy consistency: a SUMO step ``k`` reports the electricity of the interval
``(t_k - dt, t_k]``. Every BATTERY frame in that interval carries the pack state of that step,
with current and voltage from a pack model (open-circuit voltage rising with SOC, internal
resistance) solved so that ``V * I`` equals SUMO's power exactly (before the DBC's 0.05 A /
0.01 V quantisation). Integrating ``V * I`` over frames therefore reproduces the truth energy.
"""

from __future__ import annotations

import gzip
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline import DATA_DIR

#: The DBC the simulator encodes with (shipped with the project).
DBC_PATH = DATA_DIR / "dbc" / "kerb_phev.dbc"
#: The signal map for ``kerb ingest can``.
SIGNALS_PATH = DBC_PATH.with_name("kerb_phev_signals.toml")

#: (message, rate Hz, phase s)
RATES = (("SPEED", 10.0, 0.0013), ("BATTERY", 10.0, 0.0041), ("ENGINE_RPM", 5.0, 0.0077), ("ENGINE", 2.0, 0.0119))

_PETROL_G_PER_L = 745.0


@dataclass
class Pack:
    """HV pack electrical model (2015 Prius Plug-in: 56 Li-ion cells in series, ~207 V).

    ``V = ocv(SOC) - R * I`` with ``ocv = v_empty + (v_full - v_empty) * SOC``.
    """

    v_empty: float = 180.0
    v_full: float = 232.0
    r_ohm: float = 0.08

    def current_voltage(self, power_w: np.ndarray, soc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Current (A, + = discharge) and terminal voltage (V) delivering ``power_w``."""
        ocv = self.v_empty + (self.v_full - self.v_empty) * np.clip(soc, 0.0, 1.0)
        disc = np.maximum(ocv * ocv - 4.0 * self.r_ohm * power_w, 0.0)
        current = (ocv - np.sqrt(disc)) / (2.0 * self.r_ohm)
        return current, ocv - self.r_ohm * current


def _frame_times(t_from: float, t_to: float, rate: float, phase: float, rng: np.random.Generator) -> np.ndarray:
    period = 1.0 / rate
    k0 = np.ceil((t_from - phase) / period)
    k1 = np.floor((t_to - phase) / period)
    base = phase + period * np.arange(k0, k1 + 1)
    jitter = rng.normal(0.0, 0.0002, len(base)).clip(-0.0008, 0.0008)
    return np.clip(base + jitter, t_from + 1e-6, t_to)


def trip_frames(steps: pd.DataFrame, dt: float, rng: np.random.Generator, db, pack: Pack | None = None) -> list[tuple[float, int, bytes]]:
    """All CAN frames of one trip: ``[(t_unix, arbitration_id, data), ...]`` in time order."""
    if steps.empty:
        return []
    pack = pack or Pack()
    st = steps["t"].to_numpy()
    t_from, t_to = st[0] - dt, st[-1]
    power = steps["elec_wh"].to_numpy() * 3600.0 / dt
    soc = steps["soc"].to_numpy()
    fuel_lph = steps["fuel_mg"].to_numpy() / dt / 1000.0 / _PETROL_G_PER_L * 3600.0
    running = steps["fuel_mg"].to_numpy() > 0
    speed_kmh = steps["speed_ms"].to_numpy() * 3.6
    out: list[tuple[float, int, bytes]] = []
    for name, rate, phase in RATES:
        msg = db.get_message_by_name(name)
        tf = _frame_times(t_from, t_to, rate, phase, rng)
        k = np.minimum(np.searchsorted(st, tf, side="left"), len(st) - 1)  # step whose interval holds tf
        counter = (np.arange(len(tf)) % 256).tolist()
        if name == "SPEED":
            v = np.clip(np.interp(tf, st, speed_kmh), 0, 655.35).tolist()
            vals = [{"SPEED": a, "COUNTER": c} for a, c in zip(v, counter)]
        elif name == "BATTERY":
            cur, volt = pack.current_voltage(power[k], soc[k])
            vals = [{"CURRENT": i, "VOLTAGE": u, "SOC": s, "COUNTER": c}
                    for i, u, s, c in zip(cur.tolist(), volt.tolist(), (soc[k] * 100.0).tolist(), counter)]
        elif name == "ENGINE_RPM":
            rpm = np.where(running[k], 1000.0 + 28.0 * np.interp(tf, st, speed_kmh), 0.0)
            vals = [{"RPM": r, "ENGINE_RUNNING": int(on), "COUNTER": c} for r, on, c in zip(rpm.tolist(), running[k].tolist(), counter)]
        else:
            vals = [{"FUEL_RATE": min(f, 655.35), "COUNTER": c} for f, c in zip(fuel_lph[k].tolist(), counter)]
        fid = msg.frame_id
        out.extend((float(a), fid, msg.encode(v, strict=False)) for a, v in zip(tf, vals))
    out.sort(key=lambda x: (x[0], x[1]))
    return out


def write_candump(path, frames: list[tuple[float, int, bytes]], channel: str = "can0") -> int:
    """Write frames in Linux ``candump -l`` format ``(unix_time) canN ID#DATA``; returns count.

    A path ending in ``.gz`` is gzip-compressed with a zero header time and no file name, so
    equal frames give equal bytes.
    """
    text = "".join(f"({t:.6f}) {channel} {fid:03X}#{data.hex().upper()}\n" for t, fid, data in frames)
    if str(path).endswith(".gz"):
        with open(path, "wb") as raw, gzip.GzipFile(filename="", mode="wb", fileobj=raw, mtime=0) as f:
            f.write(text.encode())
    else:
        with open(path, "w", newline="\n") as f:
            f.write(text)
    return len(frames)


def load_dbc():
    """The project's DBC as a cantools database."""
    # cantools: start-up time; only DBC work needs it
    import cantools

    return cantools.database.load_file(str(DBC_PATH))
