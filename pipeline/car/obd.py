"""Battery input of the car from polled OBD-II PIDs (a dongle asking the hybrid ECU), integrating V·I.

The log is the layout ``kerb ingest obd`` reads (:mod:`pipeline.ingest.obd.read`): CSV with ``time``,
``header`` (the ECU asked, e.g. ``7E2``), ``pid`` (mode + PID, e.g. ``2198``) and ``data`` (or
the whole ``response``), one poll a row, decoded with a PID table through kerb's own equation
evaluator (:mod:`pipeline.ingest.obd.pid_expr`). The quantities ``hv_current_a`` and
``hv_voltage_v`` are the table's (Prius Gen III: ``7E2:Bty Curr`` and ``7E2:VLB``) or an
``[obd]`` section of a signal map names them.

Polls of current and voltage are separate requests a few times a second, so power is the
current of each current poll times the latest voltage, integrated with the trapezoid rule
between consecutive current polls. A gap longer than ``max_gap_s`` (the ingest's hold for
polls) is not integrated: the runtime sees the energy as stale instead of a guess. Standard
library only (no pandas/numpy), as the rest of the car path.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable, Iterator

from pipeline.car.energy import Reading
from pipeline.car.streams import parse_time
from pipeline.ingest.obd.read import OBD_MAX_GAP_S, parse_bytes, decode_response, load_pid_table, log_columns, \
    quantity_map


class ObdEnergy:
    """Energy from a polled OBD-II log.

    Parameters
    ----------
    pids : path
        The PID table CSV (``Name, ShortName, ModeAndPID, Equation, ..., Header``).
    signals : path, optional
        A signal map whose ``[obd]`` table names the PIDs (``hv_current_a = "7E2:Bty Curr"``);
        without one, the Prius Gen III names where the table has them.
    max_gap_s : float

    Attributes
    ----------
    missing : str
        Empty, or why there is no battery energy (the table has no pack current or voltage).
    rows, used_rows, bad : int
        Log rows read, rows that gave the current or voltage, rows that could not be used.
    first_problem : str
        The first unusable row (``row N: reason``), for the runtime's warning.
    """

    def __init__(self, pids, signals=None, max_gap_s: float = OBD_MAX_GAP_S):
        try:
            self.table = load_pid_table(pids)
            qmap = quantity_map(self.table, signals)
        except Exception as e:  # kerb's ingest errors name the file and the cause
            raise ValueError(str(e).splitlines()[0] if str(e) else type(e).__name__) from None
        lacking = [q for q in ("hv_current_a", "hv_voltage_v") if q not in qmap]
        self.missing = f"the PID table/map has no {' or '.join(lacking)}" if lacking else ""
        self._cur, self._volt = qmap.get("hv_current_a"), qmap.get("hv_voltage_v")
        # Only requests that carry current or voltage are decoded; the rest of a poll cycle is counted.
        self._wanted = {(d.header, d.mode_pid) for d in (self._cur, self._volt) if d is not None}
        self.max_gap_s = max_gap_s
        self.rows = self.used_rows = self.bad = 0
        self.first_problem = ""

    def _skip(self, n: int, why: str) -> None:
        self.bad += 1
        if not self.first_problem:
            self.first_problem = f"row {n}: {why}"

    def readings(self, lines: Iterable[str], name: str = "OBD log") -> Iterator[Reading]:
        """Readings (cumulative kWh since the log began) at every current poll once a voltage is known.

        Raises
        ------
        ValueError
            The log has no time/header/pid/data columns (nothing in it can be read).
        """
        rows = csv.reader(lines)
        try:
            header = next(rows)
        except StopIteration:
            return
        try:
            pos, full = log_columns(header, name)
        except Exception as e:
            raise ValueError(str(e)) from None
        it, ih, ip, idata = pos["time"], pos["header"], pos["pid"], pos["response" if full else "data"]
        width = max(it, ih, ip, idata) + 1
        cur_d, volt_d, wanted, gap = self._cur, self._volt, self._wanted, self.max_gap_s
        used, last_t, last_p, volt = 0.0, None, None, None
        for n, row in enumerate(rows, start=2):
            if not row or all(not c.strip() for c in row):
                continue
            self.rows += 1
            if len(row) < width:
                self._skip(n, f"expected {len(header)} fields, found {len(row)}")
                continue
            hdr, pid = row[ih].strip().upper(), row[ip].strip().upper().replace(" ", "")
            if (hdr, pid) not in wanted and (None, pid) not in wanted:
                continue
            try:
                t = parse_time(row[it])
            except ValueError:
                self._skip(n, f"unparseable time {row[it][:40]!r}")
                continue
            payload = parse_bytes(row[idata])
            if payload is None:
                self._skip(n, "response bytes are not hex")
                continue
            values, failures = decode_response(self.table, hdr, pid, payload, full)
            got = {id(d): v for d, v in values or ()}
            c, v = got.get(id(cur_d)), got.get(id(volt_d))
            if c is None and v is None:
                self._skip(n, "; ".join(failures) or "no current or voltage in the response")
                continue
            self.used_rows += 1
            if v is not None and math.isfinite(v):
                volt = v
            if c is None or volt is None or self.missing or not math.isfinite(c):
                continue
            p = c * volt
            if last_t is not None:
                dt = t - last_t
                if 0.0 < dt <= gap:
                    used += 0.5 * (p + last_p) * dt / 3.6e6
                elif dt <= 0.0:
                    self._skip(n, "time does not advance")
                    continue
            last_t, last_p = t, p
            yield Reading(t, used)
