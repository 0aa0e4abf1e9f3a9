"""CAN ingest for many files at once (the nightly's path): decode in parallel, write in few transactions.

``kerb ingest can`` writes file by file (:func:`pipeline.ingest.per_file.ingest_files`), and each
file re-splits the vehicle's trips. For a vehicle-year that is hundreds of daily logs, and
the per-file database work (transaction, re-split) costs more than decoding. Here:

1. every new log is decoded on its own (:func:`pipeline.ingest.can.stage.decode_can_file`,
   pure), serially or on Dask workers, results in file order;
2. the decoded files are written in one stage run (or groups of :data:`FILES_PER_TRANSACTION`):
   per file its quarantine rows, grid rows and ``ingested_files`` row exactly as the
   file-by-file path writes them, then **one** trip re-split over the group's time window.
   Rows are the same as file by file, except ``trips.split_reason``: a trip that follows a
   gap is labelled ``gap`` where the per-file windows called it ``start``.

A kill leaves whole groups in or out (each file is marked ingested in the transaction of its
rows), so the next run decodes only what is missing. A file that cannot be read is reported
in ``errors`` and not marked, so the next run tries it again; the others go on. With Dask,
workers read the log, DBC and signal-map files themselves (a remote cluster must see the
same paths).
"""

from __future__ import annotations

import time

from pipeline.dask_pool import results_with_ahead
from pipeline.db import stage_run
from pipeline.errors import KerbError
from pipeline.ingest.can.read import load_dbc
from pipeline.ingest.can.stage import can_file_result, decode_can_file
from pipeline.ingest.files import quarantine_files, record_files
from pipeline.ingest.gps.batch import new_files
from pipeline.ingest.resample import insert_grids
from pipeline.ingest.signals import load_signal_map
from pipeline.ingest.trips import GAP_S, resplit_trips
from pipeline.safeio import check_id

#: Logs written per transaction (a group is one commit and one trip re-split); None = all of
#: the call's logs in one. The re-split labels a trip's ``split_reason`` from what lies inside
#: its window ('start' for the window's first trip), so fixed group boundaries would make the
#: labels depend on where a killed batch stopped; one group per call keeps reruns identical.
FILES_PER_TRANSACTION: int | None = None

_COUNTS = ("frames_read", "frames_decoded", "frames_unknown", "frames_failed", "frames_other_channel",
           "signal_rows", "signal_rows_overlapping")
_BUS: dict = {}


def _bus(dbc: str, signals: str | None):
    """(DBC, signal map) loaded once per process."""
    key = (dbc, signals)
    if key not in _BUS:
        _BUS.clear()
        db = load_dbc(dbc)
        _BUS[key] = (db, load_signal_map(signals, db))
    return _BUS[key]


def decode_task(path: str, dbc: str, signals: str | None):
    """Decode one log (on a worker): the DecodedFile, or the error text of a bad file."""
    db, smap = _bus(dbc, signals)
    try:
        return decode_can_file(path, db, smap)
    except KerbError as e:
        return str(e)


def ingest_can_batch(con, paths, vehicle: str, dbc, signals=None, gap_s: float = GAP_S, workers: int = 1,
                     scheduler: str | None = None, decoded: dict | None = None, shas: dict | None = None) -> dict:
    """Ingest many CAN logs of one vehicle (see the module docstring).

    Parameters
    ----------
    con : duckdb.DuckDBPyConnection
    paths : list of path
    vehicle : str
    dbc, signals : path
        DBC and signal map (as for ``kerb ingest can``).
    gap_s : float
        Trip gap for the re-split.
    workers, scheduler
        Dask for the decoding (see :mod:`pipeline.dask_pool`).
    decoded : dict, optional
        sha256 -> :func:`decode_task` result or Dask future of it, submitted ahead by the caller
        (the nightly decodes the next vehicles' logs while this one is written).
    shas : dict, optional
        str(path) -> sha256 already computed by the caller.

    Returns
    -------
    dict
        The counts of ``kerb ingest can`` plus ``errors`` (one line per file not ingested).
    """
    if not vehicle:
        raise KerbError("--vehicle is required for CAN logs")

    check_id(vehicle, "--vehicle")
    dbc, signals = str(dbc), (str(signals) if signals else None)
    _bus(dbc, signals)  # a bad DBC or map is one error for the whole call
    out = {"files": len(paths), "files_ingested": 0, "files_skipped_as_already_ingested": 0, "rows_ok": 0,
           "rows_bad": 0, **{k: 0 for k in _COUNTS}, "errors": []}
    todo = new_files(con, paths, "can", out, shas)
    if not todo:
        return out
    con.execute("SET enable_progress_bar = false")
    t_parse = time.perf_counter()
    dec = results_with_ahead([(str(p), sha) for p, sha in todo], decoded, decode_task, dbc, signals,
                             workers=workers, scheduler=scheduler, desc=f"decoding CAN {vehicle}")
    out["parse_s"] = round(time.perf_counter() - t_parse, 3)  # the nightly reports it apart from the writes
    good = []
    for (p, sha), d in zip(todo, dec):
        if isinstance(d, str):
            out["errors"].append(d)
        else:
            good.append((p, sha, d))
    params = {"vehicle": vehicle, "dbc": dbc, "signals": signals, "workers": workers, "scheduler": scheduler}
    size = FILES_PER_TRANSACTION or max(len(good), 1)
    for i in range(0, len(good), size):
        group = good[i:i + size]
        with stage_run(con, "ingest.can", dict(params, files=[str(p) for p, _, _ in group])) as rec:
            lo, hi = None, None
            inserted = insert_grids(con, [(d.grid, sha) for _, sha, d in group], vehicle, "can")
            # One insert each for the group's quarantine and ingested_files rows (not one per log).
            quarantine_files(con, [(d.path, d.quarantine, sha) for _, sha, d in group], rec.run_id)
            files = []
            for (p, sha, d), rows in zip(group, inserted):
                fr = can_file_result(d, sha, vehicle, rows)
                files.append((sha, p, "can", vehicle, fr.rows_ok, fr.rows_bad))
                rec.rows_in += fr.rows_ok + fr.rows_bad
                rec.rows_out += fr.rows_ok
                out["files_ingested"] += 1
                out["rows_ok"] += fr.rows_ok
                out["rows_bad"] += fr.rows_bad
                for k in _COUNTS:
                    out[k] += fr.extra.get(k, 0)
                if vehicle in fr.windows:
                    a, b = fr.windows[vehicle]
                    lo, hi = (a, b) if lo is None else (min(lo, a), max(hi, b))
            record_files(con, files, rec.run_id)
            if lo is not None:  # ignition events and trip ids of the new signal rows
                resplit_trips(con, [vehicle], gap_s=gap_s, windows={vehicle: (lo, hi)})
            rec.message = f"{len(group)} CAN log(s) of {vehicle}: {rec.rows_out} frames decoded"
    out["workers"] = workers if scheduler is None else None
    return out

