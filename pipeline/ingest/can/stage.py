"""CAN ingest: decode each log, put the mapped signals on the 1 Hz grid, re-split trips."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from pipeline.constructs.trace import FileResult
from pipeline.errors import KerbError
from pipeline.ingest.can.read import Decoded, decode_frames, failure_rows, load_dbc, read_frames
from pipeline.ingest.files import quarantine
from pipeline.ingest.resample import grid_window, insert_grid, to_grid
from pipeline.ingest.per_file import ingest_files
from pipeline.ingest.signals import load_signal_map
from pipeline.ingest.trips import GAP_S, resplit_trips
from pipeline.progress import step

#: A grid second farther than this from every sample of a signal is NULL for it.
MAX_GAP_S = 2.0


def ingest_can(con, paths, vehicle: str, dbc, signals=None, gap_s: float = GAP_S) -> dict:
    """``kerb ingest can``: decode CAN logs into ``can_signals`` (one transaction per file).

    Parameters
    ----------
    con : duckdb.DuckDBPyConnection
    paths : list of path
        candump .log(.gz), .asc, .blf, .trc.
    vehicle : str
    dbc : path
        DBC for the bus.
    signals : path, optional
        Signal map TOML (see :mod:`pipeline.ingest.signals`).
    gap_s : float
        Trip gap for the re-split (ignition from CAN can end trips).

    Returns
    -------
    dict
        Counts incl. ``frames_read``, ``frames_decoded``, ``frames_unknown``, ``signal_rows``.
    """
    if not vehicle:
        raise KerbError("--vehicle is required for CAN logs")
    db = load_dbc(dbc)
    smap = load_signal_map(signals, db)

    def load(con, path, sha, run_id):
        fr = load_can_file(con, path, sha, run_id, vehicle, db, smap)
        if fr.windows:  # ignition events and trip ids of the signal rows, in their time window
            resplit_trips(con, [vehicle], gap_s=gap_s, windows=fr.windows)
        return fr

    out = ingest_files(con, paths, "can", load, {"vehicle": vehicle, "dbc": str(dbc), "signals": str(signals)},
                       vehicle)
    for k in ("frames_read", "frames_decoded", "frames_unknown", "frames_failed", "signal_rows"):
        out.setdefault(k, 0)
    out["signals"] = {q: f"{m}.{s}" for q, (m, s) in smap.signals.items()}
    return out


@dataclass
class DecodedFile:
    """One decoded log, ready to write: its 1 Hz grid, quarantine rows and counts."""

    path: str
    grid: object            # pandas.DataFrame (resample.to_grid layout), scale applied
    quarantine: list
    counts: Decoded
    rows_bad: int


def decode_can_file(source, db, smap) -> DecodedFile:
    """Read and decode one log (pure: touches no database, so it can run on a Dask worker)."""
    name = str(source)
    bad: list = []
    dec = decode_frames(read_frames(source, None, bad), db, smap)
    step(f"{Path(name).name}: {dec.frames_read} frames, {dec.frames_decoded} decoded, "
         f"{dec.frames_unknown} unknown id, {dec.frames_failed} failed")
    grid = to_grid(dec.samples, max_gap_s=MAX_GAP_S)
    for q, f in smap.scale.items():
        grid[q] = grid[q] * f
    dec.samples = {}  # not needed any more (and big to ship back)
    return DecodedFile(name, grid, bad + failure_rows(dec, db), dec, dec.frames_failed + len(bad))


def write_can_file(con, d: DecodedFile, sha: str, run_id, vehicle: str, grid_rows: tuple | None = None) -> FileResult:
    """Write one decoded log's grid rows and quarantine rows (caller's transaction).

    ``grid_rows``: (inserted, overlapping) when the caller already inserted the grid
    (:mod:`pipeline.ingest.can.batch` inserts a whole group at once).
    """
    quarantine(con, d.path, d.quarantine, sha, run_id)
    return can_file_result(d, sha, vehicle, grid_rows if grid_rows is not None
                           else insert_grid(con, d.grid, vehicle, sha, "can"))


def can_file_result(d: DecodedFile, sha: str, vehicle: str, grid_rows: tuple) -> FileResult:
    """The FileResult of one decoded log whose grid rows are written: ``grid_rows`` is (inserted,
    overlapping). Its quarantine rows are the caller's (:func:`write_can_file`, or one insert for a batch)."""
    inserted, overlapping = grid_rows
    c = d.counts
    return FileResult(
        path=d.path, sha256=sha, kind="can", rows_ok=c.frames_decoded, rows_bad=d.rows_bad, vehicles=[vehicle],
        windows=grid_window(d.grid, vehicle),
        extra={"frames_read": c.frames_read, "frames_decoded": c.frames_decoded,
               "frames_unknown": c.frames_unknown, "frames_failed": c.frames_failed,
               "frames_other_channel": c.frames_other_channel, "signal_rows": inserted,
               "signal_rows_overlapping": overlapping},
    )


def load_can_file(con, source, sha: str, run_id, vehicle: str, db, smap) -> FileResult:
    """Decode one log and write its grid rows and quarantine rows (caller's transaction)."""
    return write_can_file(con, decode_can_file(source, db, smap), sha, run_id, vehicle)
