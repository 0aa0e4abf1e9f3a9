"""The network as the matcher sees it: flat numpy arrays, picklable, no DuckDB handle.

Dask workers must not open the DuckDB file (one writer), so the stage reads ``segments`` and
``segment_successors`` once, packs them into a :class:`MatchNetwork` (a few MB even for a city)
and ships that to the workers, which rebuild their spatial index from the arrays.

Segment geometry is projected once to the network's metric CRS (``network_meta.crs``, UTM), so
every distance the matcher uses is in metres.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import numpy as np
import shapely

from pipeline.errors import KerbError
from pipeline.geometry import to_metric
from pipeline.match.candidates import Grid


@dataclass
class MatchNetwork:
    """Segment graph in CSR form plus metric segment geometry.

    Attributes
    ----------
    segment_ids : numpy.ndarray of str
        ``segments.segment_id`` by index.
    length : numpy.ndarray of float64
        Segment length in metres (``segments.length_m``).
    succ_ptr, succ_idx : numpy.ndarray of int32
        CSR successor lists (``segment_successors``): the successors of ``i`` are
        ``succ_idx[succ_ptr[i]:succ_ptr[i + 1]]``.
    rev : numpy.ndarray of int32
        Index of the reverse twin (``reverse_segment_id``) or -1.
    xy, geom_ptr : numpy.ndarray
        Vertices of all segments (metres, metric CRS), segment ``i`` owning rows
        ``geom_ptr[i]:geom_ptr[i + 1]``.
    crs : str
        The metric CRS (e.g. ``EPSG:32635``).
    osm_way_id : numpy.ndarray of int64
        OSM way of each segment (used by the Kubicka benchmark's ground truth).
    """

    segment_ids: np.ndarray
    length: np.ndarray
    succ_ptr: np.ndarray
    succ_idx: np.ndarray
    rev: np.ndarray
    xy: np.ndarray
    geom_ptr: np.ndarray
    crs: str
    osm_way_id: np.ndarray
    _lines: np.ndarray | None = field(default=None, repr=False, compare=False)
    _grid: object | None = field(default=None, repr=False, compare=False)
    _index: dict | None = field(default=None, repr=False, compare=False)
    _to_metric: object | None = field(default=None, repr=False, compare=False)
    _fp: str | None = field(default=None, repr=False, compare=False)
    _geom_length: np.ndarray | None = field(default=None, repr=False, compare=False)

    # -- construction -------------------------------------------------------------------
    @classmethod
    def from_frames(cls, segments, successors, crs: str) -> "MatchNetwork":
        """Build from a segments DataFrame (WKB WGS84 ``geometry``) and a successors DataFrame.

        Parameters
        ----------
        segments : pandas.DataFrame
            Columns ``segment_id, length_m, reverse_segment_id, geometry`` (WKB) and
            optionally ``osm_way_id``.
        successors : pandas.DataFrame
            Columns ``segment_id, next_segment_id``.
        crs : str
            Metric CRS to project to (``EPSG:XXXXX``).
        """
        if len(segments) == 0:
            raise KerbError("segments: the network is empty (run `kerb network build` first)")
        segments = segments.sort_values("segment_id", kind="stable").reset_index(drop=True)
        ids = segments["segment_id"].to_numpy(dtype=object)
        index = {s: i for i, s in enumerate(ids)}
        n = len(ids)
        # DuckDB returns BLOBs as bytearray; shapely wants bytes.
        lines = shapely.from_wkb([bytes(g) for g in segments["geometry"]])
        coords, owner = shapely.get_coordinates(lines, return_index=True)
        tf = to_metric(crs)
        x, y = tf.transform(coords[:, 0], coords[:, 1])
        xy = np.column_stack([x, y]).astype(np.float64)
        geom_ptr = np.zeros(n + 1, dtype=np.int64)
        np.add.at(geom_ptr, owner + 1, 1)
        geom_ptr = np.cumsum(geom_ptr)
        src = successors["segment_id"].map(index)
        dst = successors["next_segment_id"].map(index)
        ok = src.notna() & dst.notna()
        src = src[ok].to_numpy(dtype=np.int64)
        dst = dst[ok].to_numpy(dtype=np.int64)
        order = np.lexsort((dst, src))
        src, dst = src[order], dst[order]
        succ_ptr = np.zeros(n + 1, dtype=np.int64)
        np.add.at(succ_ptr, src + 1, 1)
        succ_ptr = np.cumsum(succ_ptr).astype(np.int32)
        rev = np.full(n, -1, dtype=np.int32)
        if "reverse_segment_id" in segments:
            r = segments["reverse_segment_id"].map(index)
            has = r.notna().to_numpy()
            rev[has] = r[has].to_numpy(dtype=np.int64)
        way = (segments["osm_way_id"].fillna(-1).to_numpy(dtype=np.int64)
               if "osm_way_id" in segments else np.full(n, -1, dtype=np.int64))
        length = segments["length_m"].to_numpy(dtype=np.float64)
        return cls(segment_ids=ids, length=length, succ_ptr=succ_ptr,
                   succ_idx=dst.astype(np.int32), rev=rev, xy=xy, geom_ptr=geom_ptr,
                   crs=crs, osm_way_id=way)

    @classmethod
    def from_db(cls, con) -> "MatchNetwork":
        """Read the network tables of a kerb database.

        Raises
        ------
        KerbError
            When no network has been built.
        """
        segs = con.execute(
            "SELECT segment_id, osm_way_id, length_m, reverse_segment_id, geometry FROM segments"
        ).df()
        if segs.empty:
            raise KerbError("segments: the network is empty (run `kerb network build` first)")
        succ = con.execute("SELECT segment_id, next_segment_id FROM segment_successors").df()
        row = con.execute("SELECT value FROM network_meta WHERE key = 'crs'").fetchone()
        if row is None:
            raise KerbError("network_meta: no 'crs' entry (rebuild the network with `kerb network build`)")
        crs = row[0] if ":" in str(row[0]) else f"EPSG:{row[0]}"
        return cls.from_frames(segs, succ, crs)

    # -- derived, rebuilt lazily (not pickled) -----------------------------------------
    def __getstate__(self):
        state = dict(self.__dict__)
        for k in ("_lines", "_grid", "_index", "_to_metric", "_geom_length"):
            state[k] = None
        return state

    @property
    def n(self) -> int:
        """Number of segments."""
        return len(self.segment_ids)

    @property
    def lines(self) -> np.ndarray:
        """Metric shapely LineStrings, one per segment."""
        if self._lines is None:
            owner = np.repeat(np.arange(self.n), np.diff(self.geom_ptr))
            self._lines = shapely.linestrings(self.xy, indices=owner)
        return self._lines

    @property
    def geom_length(self) -> np.ndarray:
        """Length of each segment's metric polyline (offsets are measured along it)."""
        if self._geom_length is None:
            d = np.hypot(*np.diff(self.xy, axis=0).T)
            owner = np.repeat(np.arange(self.n), np.diff(self.geom_ptr))
            same = owner[1:] == owner[:-1]  # steps inside one segment, not across two
            self._geom_length = np.bincount(owner[1:][same], weights=d[same], minlength=self.n)
        return self._geom_length

    @property
    def grid(self):
        """Spatial index of the candidate search (:class:`~pipeline.match.candidates.Grid`)."""
        if self._grid is None:
            self._grid = Grid(self.xy, self.geom_ptr)
        return self._grid

    @property
    def index(self) -> dict:
        """segment_id -> array index."""
        if self._index is None:
            self._index = {s: i for i, s in enumerate(self.segment_ids)}
        return self._index

    def to_metric(self, lon, lat) -> np.ndarray:
        """Project WGS84 lon/lat arrays to the metric CRS; returns an (n, 2) array."""
        if self._to_metric is None:
            self._to_metric = to_metric(self.crs)
        x, y = self._to_metric.transform(np.asarray(lon, float), np.asarray(lat, float))
        return np.column_stack([x, y])

    def fingerprint(self) -> str:
        """Hash of ids, lengths and successors: workers cache one matcher per fingerprint."""
        if self._fp is not None:
            return self._fp
        h = hashlib.sha256()
        h.update("\n".join(self.segment_ids.tolist()).encode())
        h.update(np.round(self.length, 3).tobytes())
        h.update(self.succ_ptr.tobytes())
        h.update(self.succ_idx.tobytes())
        self._fp = h.hexdigest()[:16]
        return self._fp
