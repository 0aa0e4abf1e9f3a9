"""A trace as read from a file: chunks of raw rows before validation, and what one file yielded."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import pandas as pd


@dataclass
class RawChunk:
    """Rows of one input file as read, before validation.

    Attributes
    ----------
    row_number : numpy.ndarray of int64
        Position of each row in the file as a user counts it (CSV: line number).
    lat, lon : sequence
        Coordinates as read (text or numbers).
    time : sequence, optional
        Timestamps as read; or give ``time_us`` (+ ``time_reason``) when the reader computed them.
    speed_kmh : sequence, optional
        Speed as read; multiplied by ``speed_factor`` to get km/h.
    vehicle_id, source_trip : numpy.ndarray of object, optional
        When the file names vehicles / trips per row (VED, FCD).
    raw : callable
        ``raw(i)`` -> the i-th row's text, built only for rows that go to quarantine.
    bad : list of (row_number, reason, raw)
        Rows the reader could not even split into fields.
    signals : pandas.DataFrame, optional
        Per-row vehicle signals carried in the same file (VED), in ``can_signals`` units.
    """

    row_number: np.ndarray
    lat: object
    lon: object
    raw: Callable[[int], str]
    time: object = None
    time_us: np.ndarray | None = None
    time_reason: np.ndarray | None = None
    speed_kmh: object = None
    speed_factor: float = 1.0
    vehicle_id: np.ndarray | None = None
    source_trip: np.ndarray | None = None
    bad: list = field(default_factory=list)
    signals: pd.DataFrame | None = None
    signal_reason: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.row_number)


@dataclass
class FileResult:
    """What ingesting one file did (one ``ingested_files`` row)."""

    path: str
    sha256: str
    kind: str
    skipped: bool = False
    rows_ok: int = 0
    rows_bad: int = 0
    vehicles: list = field(default_factory=list)
    extra: dict = field(default_factory=dict)
    #: vehicle -> (first, last) epoch microseconds of the rows added (what trips must be re-split)
    windows: dict = field(default_factory=dict)
