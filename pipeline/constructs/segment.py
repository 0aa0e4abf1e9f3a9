"""Segments of the road network as computed from an OSM file (with successors and SUMO mapping), not yet stored."""

from __future__ import annotations

import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd


@dataclass
class PreparedNetwork:
    """Everything ``kerb network build`` writes, computed and validated before the database is touched.

    Attributes
    ----------
    segments, successors : pandas.DataFrame
        Rows of ``segments`` (geometry as WKB) and ``segment_successors``.
    mapping : pandas.DataFrame or None
        Rows of ``segment_sumo`` (None when built without SUMO).
    meta : dict
        Rows of ``network_meta`` except ``sumo_net`` and ``fingerprint`` (known at write time).
    sumo_net_tmp : Path or None
        The freshly built ``.net.xml`` in the scratch folder, moved into place on commit.
    params : dict
        The stage parameters for the ``runs`` row.
    """

    segments: pd.DataFrame
    successors: pd.DataFrame
    mapping: pd.DataFrame | None
    meta: dict
    sumo_net_tmp: Path | None
    params: dict
    scratch: tempfile.TemporaryDirectory | None = field(default=None, repr=False)

    def cleanup(self) -> None:
        """Remove the scratch folder (OSM XML copies, an unused net)."""
        if self.scratch is not None:
            self.scratch.cleanup()
            self.scratch = None
