"""OBD-II ingest: polled log rows -> ``obd_values`` and the 1 Hz grid in ``can_signals``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.constructs.trace import FileResult
from pipeline.errors import KerbError
from pipeline.ingest.files import quarantine
from pipeline.ingest.obd.read import OBD_MAX_GAP_S, PidTable, parse_bytes, decode_response, load_pid_table, \
    log_columns, quantity_map, standard_table
from pipeline.ingest.resample import grid_window, insert_grid, to_grid
from pipeline.ingest.per_file import ingest_files
from pipeline.ingest.textio import chunked, csv_with_header, source_name
from pipeline.ingest.timestamps import parse_times
from pipeline.ingest.trips import GAP_S, resplit_trips

def ingest_obd(con, paths, vehicle: str, pids=None, signals=None, gap_s: float = GAP_S) -> dict:
    """``kerb ingest obd``: decode polled OBD-II logs (one transaction per file).

    Parameters
    ----------
    con : duckdb.DuckDBPyConnection
    paths : list of path
    vehicle : str
    pids : path, optional
        PID table CSV; without it the standard SAE J1979 mode 01 PIDs.
    signals : path, optional
        TOML with an ``[obd]`` table: quantity = "HEADER:ShortName".

    Returns
    -------
    dict
        Counts, ``rows_unknown_pid``, ``values``, ``signal_rows``, ``pids_refused``.
    """
    if not vehicle:
        raise KerbError("--vehicle is required for OBD logs")
    table = load_pid_table(pids) if pids is not None else standard_table()
    qmap = quantity_map(table, signals, standard=pids is None)

    def load(con, path, sha, run_id):
        fr = load_obd_file(con, path, sha, run_id, vehicle, table, qmap)
        if fr.windows:  # ignition events and trip ids of the signal rows, in their time window
            resplit_trips(con, [vehicle], gap_s=gap_s, windows=fr.windows)
        return fr

    out = ingest_files(con, paths, "obd", load, {"vehicle": vehicle, "pids": str(pids)}, vehicle)
    for k in ("rows_unknown_pid", "values", "signal_rows"):
        out.setdefault(k, 0)
    out["quantities"] = {q: f"{d.header or '*'}:{d.short}" for q, d in qmap.items()}
    out["pids_refused"] = [{"row": r, "pid": s, "reason": why} for r, s, why in table.refused]
    return out


def load_obd_file(con, source, sha: str, run_id, vehicle: str, table: PidTable, qmap: dict) -> FileResult:
    """Decode one polled log and store it (caller's transaction)."""
    name = source_name(source)
    header, rows = csv_with_header(source)
    pos, full = log_columns(header, name)
    width = len(header)
    ok = bad = unknown = nvalues = 0
    samples: dict[str, tuple[list, list]] = {q: ([], []) for q in qmap}
    wanted = {id(d): q for q, d in qmap.items()}
    for block in chunked(rows):
        good = [(ln, f) for ln, f, e in block if f is not None and len(f) == width]
        qrows = [(ln, e or f"expected {width} fields, found {len(f)}", None if f is None else ",".join(f)[:1000])
                 for ln, f, e in block if f is None or len(f) != width]
        t_us, treason = parse_times([f[pos["time"]] for _, f in good])
        vals = {"vehicle_id": [], "t": [], "header": [], "mode_pid": [], "name": [], "short_name": [],
                "value": [], "unit": [], "row_number": []}
        for i, (ln, f) in enumerate(good):
            raw = ",".join(f)[:1000]
            hdr = f[pos["header"]].strip().upper()
            pid = f[pos["pid"]].strip().upper().replace(" ", "")
            payload = parse_bytes(f[pos["response" if full else "data"]])
            if treason[i] is not None:
                qrows.append((ln, treason[i], raw))
                continue
            if not hdr or not pid or len(pid) % 2 or parse_bytes(pid) is None:
                qrows.append((ln, f"unreadable header/PID {hdr!r} {pid!r}", raw))
                continue
            if payload is None:
                qrows.append((ln, "response bytes are not hex", raw))
                continue
            decoded, failures = decode_response(table, hdr, pid, payload, full)
            if failures:
                qrows.append((ln, "; ".join(failures)[:1000], raw))
            elif decoded is None:
                unknown += 1
                continue
            else:
                ok += 1
            for d, v in decoded or ():
                vals["vehicle_id"].append(vehicle); vals["t"].append(t_us[i]); vals["header"].append(hdr)
                vals["mode_pid"].append(pid); vals["name"].append(d.name); vals["short_name"].append(d.short)
                vals["value"].append(v); vals["unit"].append(d.unit); vals["row_number"].append(ln)
                q = wanted.get(id(d))
                if q is not None:
                    samples[q][0].append(t_us[i] / 1e6)
                    samples[q][1].append(v)
        if vals["t"]:
            df = pd.DataFrame(vals)
            df["t"] = pd.to_datetime(np.asarray(vals["t"], dtype=np.int64), unit="us", utc=True)
            df["file_sha256"] = sha
            con.from_df(df[["vehicle_id", "t", "header", "mode_pid", "name", "short_name", "value", "unit",
                            "file_sha256", "row_number"]]).insert_into("obd_values")
            nvalues += len(df)
        quarantine(con, name, qrows, sha, run_id)
        bad += len(qrows)
    grid = to_grid({q: (np.asarray(t), np.asarray(v)) for q, (t, v) in samples.items()}, max_gap_s=OBD_MAX_GAP_S)
    inserted, overlapping = insert_grid(con, grid, vehicle, sha, "obd") if qmap else (0, 0)
    return FileResult(path=name, sha256=sha, kind="obd", rows_ok=ok, rows_bad=bad, vehicles=[vehicle],
                      windows=grid_window(grid, vehicle),
                      extra={"rows_unknown_pid": unknown, "values": nvalues, "signal_rows": inserted,
                             "signal_rows_overlapping": overlapping})
