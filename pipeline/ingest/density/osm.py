"""d_s from OpenStreetMap: a pedestrian-density proxy for cities without footfall counters.

What OSM has near a road says how many people walk there: shops, cafés and pubs, other
amenities (banks, pharmacies, libraries...), public-transport stops, schools, footways and
crossings, building entrances. The proxy counts those *places* around every segment with the
same Gaussian distance kernel the footfall placement uses (:mod:`pipeline.ingest.density.stage`,
σ = 150 m, cut off at 3σ), one count per place kind k::

    F_sk = Σ_{places q of kind k} K(d_sq),    K(d) = exp(-d² / 2σ²)

(a footway counts once per 10 m of its length), and shapes it over the day with a profile per
kind (shops busy 10-18 h, food at lunch and in the evening, stops at the commute peaks,
schools at 8 and 15 h ...)::

    d_s(h) = Σ_k F_sk · B_k(h),    B_k(h) = β_k P_k(h) >= 0

``B`` (persons per hour per kernel-weighted place, by kind and hour) is fitted on Dublin's
hourly footfall counters (:mod:`pipeline.ingest.density.osm_fit`; ``python -m bench
bench_density_osm`` refits it and prints the rank correlations, also on counters held out of
the fit) and shipped as ``data/osm_density_profile.json``; :data:`PRIOR_PROFILES` (the
documented shapes the fit starts from and is shrunk towards) stand in when that file is absent.
Values are therefore in Dublin-calibrated persons per hour, the unit of the counters.

Places are read with pyosmium (libosmium), as the network stage reads its input: nodes, and
ways at the mean of their node locations (``with_locations``).
"""

from __future__ import annotations

import bz2
import gzip
import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import shapely

from pipeline import DATA_DIR
from pipeline.db import stage_run
from pipeline.errors import InputFileError, KerbError
from pipeline.ingest import textio
from pipeline.ingest.density.stage import upsert_density
from pipeline.ingest.files import is_ingested, record_file
from pipeline.network.osm import check_osm_path
from pipeline.network.store import metric_crs, require_network, segments_frame
from pipeline.safeio import file_sha256, open_input

SIGMA_M = 150.0
CUTOFF_M = 3 * SIGMA_M
#: A footway (or pedestrian street, steps, path) is one place per this many metres.
FOOTWAY_STEP_M = 10.0
KINDS = ("shop", "food", "amenity", "transit", "school", "footway", "crossing", "entrance")
PROFILE_FILE = DATA_DIR / "osm_density_profile.json"

_FOOD = {"restaurant", "cafe", "fast_food", "pub", "bar", "food_court", "ice_cream", "biergarten", "nightclub"}
_SCHOOL = {"school", "kindergarten", "college", "university"}
# Street furniture and car infrastructure: tagged amenity, but nobody walks to them.
_NOT_A_PLACE = {"bench", "waste_basket", "waste_disposal", "recycling", "bicycle_parking", "motorcycle_parking",
                "parking", "parking_space", "parking_entrance", "vending_machine", "post_box", "telephone",
                "clock", "nameplate", "life_ring", "charging_station", "fuel", "car_wash", "grit_bin",
                "drinking_water", "hunting_stand", "loading_dock", "bicycle_rental", "taxi"}
_TRANSIT_PT = {"platform", "stop_position", "station"}
_TRANSIT_RAIL = {"station", "halt", "tram_stop", "subway_entrance"}
_FOOTWAYS = {"footway", "pedestrian", "steps", "path"}


def _shape(peaks: list[tuple[float, float, float]], floor: float) -> list[float]:
    """24 hourly values: ``floor`` plus Gaussian bumps (hour, width h, height), peak 1."""
    h = np.arange(24) + 0.5
    v = floor + sum(a * np.exp(-((h - c) ** 2) / (2 * w * w)) for c, w, a in peaks)
    return list(np.round(v / v.max(), 3))


#: Documented prior day shapes per kind (relative, peak 1; local time): opening hours and
#: the usual rhythm of each kind of place. The fit rescales them and may reshape them.
PRIOR_PROFILES = {
    "shop": _shape([(14.0, 3.5, 1.0)], 0.02),
    "food": _shape([(13.0, 1.5, 0.8), (19.5, 2.0, 1.0)], 0.05),
    "amenity": _shape([(12.5, 3.5, 1.0)], 0.03),
    "transit": _shape([(8.0, 1.2, 1.0), (17.5, 1.5, 0.9), (13.0, 4.0, 0.5)], 0.03),
    "school": _shape([(8.2, 0.8, 1.0), (15.2, 1.0, 0.8), (12.0, 3.0, 0.3)], 0.0),
    "footway": _shape([(8.5, 1.2, 0.6), (13.0, 3.0, 1.0), (17.5, 1.5, 0.7)], 0.04),
    "crossing": _shape([(8.5, 1.2, 0.6), (13.0, 3.0, 1.0), (17.5, 1.5, 0.7)], 0.04),
    "entrance": _shape([(8.5, 1.5, 0.7), (13.0, 3.5, 1.0), (18.0, 2.0, 0.6)], 0.04),
}


def place_kind(tags) -> str | None:
    """The place kind of an OSM object's tags (None: not a place people walk to or along)."""
    if tags.get("shop"):
        return "shop"
    a = tags.get("amenity")
    if a in _SCHOOL:
        return "school"
    if a in _FOOD:
        return "food"
    if (tags.get("highway") == "bus_stop" or tags.get("public_transport") in _TRANSIT_PT
            or tags.get("railway") in _TRANSIT_RAIL):
        return "transit"
    if a and a not in _NOT_A_PLACE:
        return "amenity"
    if tags.get("highway") == "crossing" or tags.get("footway") == "crossing":
        return "crossing"
    if tags.get("highway") in _FOOTWAYS:
        return "footway"
    if tags.get("entrance"):
        return "entrance"
    return None


def check_osm_bounds(path: Path) -> None:
    """Refuse an OSM input libosmium should not be handed: not a regular file (a FIFO would
    block the reader), over the per-file cap of ``[ingest] max_decompressed_mb`` on disk or,
    for OSM XML (plain, .gz, .bz2), after decompression, or XML with a DTD or entity
    declaration (an entity bomb). The XML check is one streaming pass with a fixed buffer.

    PBF is bounded on disk only: libosmium refuses any PBF blob over 32 MB decompressed
    (its ``max_uncompressed_blob_size``), and places are kept as points, not the file.

    Raises
    ------
    InputFileError
        Naming the file and the cap.
    """
    f, st = open_input(path, "OSM file")
    cap = textio.LIMITS.max_decompressed_bytes
    with f:
        if st.st_size > cap:
            raise InputFileError(path, f"{st.st_size} bytes on disk, over the per-file cap of {cap} bytes "
                                       "([ingest] max_decompressed_mb)")
        name = path.name.lower()
        if name.endswith(".pbf"):
            return
        inner = bz2.BZ2File(f) if name.endswith(".bz2") else (gzip.GzipFile(fileobj=f) if name.endswith(".gz") else f)
        stream = textio.CappedStream(inner, str(path), lines=False)
        tail = b""
        try:
            while block := stream.read(1 << 20):
                seen = tail + block
                if b"<!ENTITY" in seen or b"<!DOCTYPE" in seen:
                    raise InputFileError(path, "OSM XML with a DTD or entity declaration (refused: no entities)")
                tail = seen[-16:]
        except (OSError, EOFError, ValueError) as e:
            raise InputFileError(path, f"not a readable OSM file: {e}") from None


def read_places(path: str | Path) -> pd.DataFrame:
    """Every place of :data:`KINDS` in an OSM file, as points.

    Parameters
    ----------
    path : path
        ``.osm``, ``.osm.gz``, ``.osm.bz2`` or ``.osm.pbf``.

    Returns
    -------
    pandas.DataFrame
        kind, lon, lat, weight (1 per place; a footway one per :data:`FOOTWAY_STEP_M` metres,
        spread along it).

    Raises
    ------
    InputFileError
        Missing or unreadable file.
    """
    # osmium: only the OSM readers need it
    import osmium

    path = Path(path)
    check_osm_path(path)
    check_osm_bounds(path)
    rows: list[tuple[str, float, float, float]] = []
    try:
        fp = osmium.FileProcessor(str(path), osmium.osm.NODE | osmium.osm.WAY).with_locations()
        for obj in fp:
            kind = place_kind(obj.tags)
            if kind is None:
                continue
            if obj.is_node():
                if obj.location.valid():
                    rows.append((kind, obj.location.lon, obj.location.lat, 1.0))
                continue
            pts = np.array([(n.lon, n.lat) for n in obj.nodes if n.location.valid()])
            if not len(pts):
                continue
            if kind == "footway" and len(pts) > 1:
                rows.extend((kind, x, y, w) for x, y, w in _along(pts))
            else:  # a shop or school drawn as a building outline: its middle
                rows.append((kind, float(pts[:, 0].mean()), float(pts[:, 1].mean()), 1.0))
    except RuntimeError as e:
        raise InputFileError(path, f"not a readable OSM file ({str(e).splitlines()[0] if str(e) else e})") from None
    return pd.DataFrame(rows, columns=["kind", "lon", "lat", "weight"])


def _along(pts: np.ndarray):
    """Points every ~:data:`FOOTWAY_STEP_M` along a lon/lat polyline, weight = metres / step."""
    lat0 = math.radians(float(pts[:, 1].mean()))
    xy = np.column_stack([pts[:, 0] * 111_320.0 * math.cos(lat0), pts[:, 1] * 110_540.0])
    seg = np.hypot(*np.diff(xy, axis=0).T)
    total = float(seg.sum())
    if total <= 0:
        return [(float(pts[0, 0]), float(pts[0, 1]), 0.0)]
    n = max(1, int(round(total / FOOTWAY_STEP_M)))
    at = (np.arange(n) + 0.5) * total / n
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    lon, lat = np.interp(at, cum, pts[:, 0]), np.interp(at, cum, pts[:, 1])
    w = total / n / FOOTWAY_STEP_M
    return [(float(a), float(b), w) for a, b in zip(lon, lat)]


def place_features(con, places: pd.DataFrame, sigma_m: float = SIGMA_M, cutoff_m: float = CUTOFF_M) -> pd.DataFrame:
    """F_sk: kernel-weighted place counts per segment (rows) and kind (columns :data:`KINDS`).

    Every segment of the network has a row (zeros where nothing is near).
    """
    # geopandas: start-up time; only the spatial joins need it
    import geopandas as gpd

    segs = segments_frame(con)[["segment_id", "geometry"]]
    segs = segs.to_crs(metric_crs(con))
    out = pd.DataFrame(0.0, index=pd.Index(segs["segment_id"], name="segment_id"), columns=list(KINDS))
    if places.empty:
        return out
    pts = gpd.GeoSeries(gpd.points_from_xy(places["lon"], places["lat"]), crs=4326).to_crs(segs.crs)
    ip, iseg = segs.sindex.query(pts.to_numpy(), predicate="dwithin", distance=cutoff_m)
    d = shapely.distance(pts.to_numpy()[ip], segs.geometry.to_numpy()[iseg])
    w = np.exp(-(d**2) / (2 * sigma_m**2)) * places["weight"].to_numpy()[ip]
    pairs = pd.DataFrame({"segment_id": segs["segment_id"].to_numpy()[iseg],
                          "kind": places["kind"].to_numpy()[ip], "w": w})
    f = pairs.pivot_table(index="segment_id", columns="kind", values="w", aggfunc="sum", fill_value=0.0)
    out.loc[f.index, [k for k in KINDS if k in f.columns]] = f[[k for k in KINDS if k in f.columns]].to_numpy()
    return out


@dataclass
class Profile:
    """B_k(h): persons per hour per kernel-weighted place of kind k at hour h (24 x kinds)."""

    b: pd.DataFrame            # index hour 0-23, columns KINDS
    source: str                # where it came from (the fit's facts, or "prior")

    def density(self, features: pd.DataFrame) -> pd.DataFrame:
        """d_s(h) for every segment of ``features``: long frame segment_id, hour, persons."""
        m = features[list(KINDS)].to_numpy() @ self.b[list(KINDS)].to_numpy().T
        wide = pd.DataFrame(m, index=features.index, columns=range(24))
        return wide.stack().rename("persons").rename_axis(["segment_id", "hour"]).reset_index()

    def to_json(self, path: Path, facts: dict) -> Path:
        """Write the profile (and the facts of the fit that made it)."""
        path.write_text(json.dumps({"kinds": list(KINDS), "sigma_m": SIGMA_M,
                                    "b": {k: [round(float(v), 6) for v in self.b[k]] for k in KINDS},
                                    "fit": facts}, indent=1) + "\n")
        return path


def prior_profile(scale: float = 1.0) -> Profile:
    """The documented prior shapes, ``scale`` persons per hour per place at their peak."""
    return Profile(pd.DataFrame({k: np.array(v) * scale for k, v in PRIOR_PROFILES.items()}), "prior")


def load_profile(path: Path | None = None) -> Profile:
    """The shipped (Dublin-fitted) profile, or :func:`prior_profile` when there is none."""
    path = Path(path) if path else PROFILE_FILE
    if not path.exists():
        return prior_profile()
    try:
        raw = json.loads(path.read_text())
        b = pd.DataFrame({k: [float(x) for x in raw["b"][k]] for k in KINDS})
    except (ValueError, KeyError, TypeError) as e:
        raise InputFileError(path, f"not an OSM density profile ({type(e).__name__}: {e})") from None
    if b.shape != (24, len(KINDS)) or not np.isfinite(b.to_numpy()).all() or (b.to_numpy() < 0).any():
        raise InputFileError(path, "profile must hold 24 finite non-negative values per kind")
    return Profile(b, f"{path.name}: {raw.get('fit', {}).get('summary', 'fitted')}")


def ingest_osm_density(con, osm: str | Path | None = None, profile: str | Path | None = None) -> dict:
    """The OSM proxy for the built network into ``pedestrian_density`` (source ``osm``).

    Parameters
    ----------
    con : duckdb.DuckDBPyConnection
    osm : path, optional
        OSM file to read places from; default: the file the network was built from.
    profile : path, optional
        A profile JSON (default: the shipped Dublin fit, :data:`PROFILE_FILE`).

    Returns
    -------
    dict
        files, files_skipped_as_already_ingested, rows_ok (places read), rows_bad, format,
        segments, segments_with_places, rows_written, places per kind, profile.
    """
    m = require_network(con)
    if osm is None:
        osm = m.get("source_path")
        if not osm or not Path(osm).exists():
            raise KerbError(f"the OSM file the network was built from ({osm!r}) is gone: give --osm FILE")
    osm = Path(osm)
    prof = load_profile(profile)
    sha_src = file_sha256(osm)
    # Same places on another network, or with another profile, is a new input.
    sha = hashlib.sha256(f"{sha_src}|{m.get('fingerprint')}|{prof.b.to_numpy().tobytes().hex()}".encode()).hexdigest()
    result = {"files": 1, "files_skipped_as_already_ingested": 0, "rows_ok": 0, "rows_bad": 0, "format": "osm"}
    if is_ingested(con, sha, "density"):
        result.update(files=0, files_skipped_as_already_ingested=1)
        return result
    with stage_run(con, "ingest.density", {"path": str(osm), "format": "osm", "profile": prof.source}) as rec:
        places = read_places(osm)
        feats = place_features(con, places)
        dens = prof.density(feats)
        # A segment with no place near it is a quiet street, not an unknown one: its row is 0.
        written = upsert_density(con, "pedestrian_density", "hour", dens, "osm")
        record_file(con, sha, osm, "density", None, len(places), 0, rec.run_id)
        rec.rows_in, rec.rows_out = len(places), written
        near = int((feats.to_numpy().sum(axis=1) > 0).sum())
        rec.message = f"osm: {len(places)} places, {near} of {len(feats)} segments near one"
    result.update(rows_ok=len(places), segments=len(feats), segments_with_places=near, rows_written=written,
                  places={k: int((places["kind"] == k).sum()) for k in KINDS}, profile=prof.source,
                  peak_persons=round(float(dens["persons"].max()), 1) if len(dens) else 0.0)
    return result
