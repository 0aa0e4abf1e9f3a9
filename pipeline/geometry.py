"""Geometry on the Earth, in one place: distances, the UTM zone of a place, coordinate transformers.

Every stage measures with these: the network's segment lengths (UTM metres, the WGS84
ellipsoid for the graph's total), the GPS fix checks (great circle), the matcher's metric
frame, the SUMO net's projection, the simulator's walks. Two great-circle formulas are kept on
purpose: :func:`haversine_m` on the mean Earth radius, and :func:`osmnx_great_circle_m`, which
repeats osmnx's own (its radius, its order of operations) so that lengths agree with osmnx's to
the bit.
"""

from __future__ import annotations

import math

import numpy as np
from pyproj import Geod, Transformer

#: Longitude/latitude on WGS84, the CRS of every input.
WGS84 = "EPSG:4326"
#: Mean Earth radius (IUGG, m).
EARTH_RADIUS_M = 6371008.8
#: osmnx's Earth radius (m), for :func:`osmnx_great_circle_m`.
OSMNX_EARTH_RADIUS_M = 6_371_009
#: The WGS84 ellipsoid, for geodesic distances.
GEOD = Geod(ellps="WGS84")


def haversine_m(lat1, lon1, lat2, lon2):
    """Great-circle distance in metres on the mean Earth radius (numpy arrays or floats)."""
    p1 = np.radians(lat1)
    p2 = np.radians(lat2)
    a = np.sin((p2 - p1) / 2) ** 2 + np.cos(p1) * np.cos(p2) * np.sin(np.radians(lon2 - lon1) / 2) ** 2
    return 2.0 * EARTH_RADIUS_M * np.arcsin(np.sqrt(np.minimum(1.0, a)))


def osmnx_great_circle_m(a, b) -> np.ndarray:
    """osmnx's ``distance.great_circle`` (haversine) between (lon, lat) rows of ``a`` and ``b``."""
    y1, x1, y2, x2 = np.deg2rad(a[:, 1]), np.deg2rad(a[:, 0]), np.deg2rad(b[:, 1]), np.deg2rad(b[:, 0])
    h = np.sin((y2 - y1) / 2) ** 2 + np.cos(y1) * np.cos(y2) * np.sin((x2 - x1) / 2) ** 2
    return 2 * OSMNX_EARTH_RADIUS_M * np.arcsin(np.sqrt(np.clip(h, 0, 1)))


def utm_epsg(lon: float, lat: float) -> str:
    """EPSG code (``"EPSG:326zz"`` north / ``"EPSG:327zz"`` south) of the UTM zone of a point."""
    zone = int(math.floor((lon + 180.0) / 6.0)) % 60 + 1
    return f"EPSG:{32600 + zone if lat >= 0 else 32700 + zone}"


def transformer(src: str, dst: str) -> Transformer:
    """A pyproj transformer from ``src`` to ``dst`` in (x, y) = (lon, lat) order.

    A new one each call: pyproj transformers are not to be shared between threads.
    """
    return Transformer.from_crs(src, dst, always_xy=True)


def to_metric(crs: str) -> Transformer:
    """WGS84 (lon, lat) -> ``crs``."""
    return transformer(WGS84, crs)


def to_lonlat(crs: str) -> Transformer:
    """``crs`` -> WGS84 (lon, lat)."""
    return transformer(crs, WGS84)
