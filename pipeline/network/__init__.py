"""The road-network stage: OSM file -> segments, successors, SUMO net and mapping.

Public API (other stages use these names)
-----------------------------------------
- :func:`build_network` — the stage itself (``kerb network build``); it is
  :func:`prepare_network` (no database) followed by :func:`write_prepared` (one transaction).
- :func:`network_info`, :func:`network_fingerprint` (computed), :func:`stored_fingerprint` (as built),
  :func:`metric_crs`, :func:`sumo_net_path`.
- :func:`segments_frame` (GeoDataFrame), :func:`segment_graph` (networkx DiGraph of segments).
- :func:`export_segments` (GeoParquet).
- :func:`sumo_route_for_segments` (the edges of ``sumo_route.route_for_segments``: the route that
  drives a segment sequence, with its gap fills), :func:`segments_for_sumo_position`,
  :class:`SumoPositionMapper` (fast, for the simulator's per-step lookups; ``lookup`` SUMO ->
  segment and ``to_sumo`` segment -> SUMO), :func:`load_sumo_net`.

Modules: ``osm`` (reading/validating OSM, PBF -> XML, drivable filter), ``segments`` (cutting
edges, ids, successors), ``sumo_build`` (netconvert + mapping), ``sumo_lookup`` (using the
mapping), ``sumo_route`` (segment sequences -> SUMO routes), ``store`` (tables in and out), ``stage`` (the stage: build_network), ``check`` (mapping quality).
"""

import importlib

# Names are resolved lazily (PEP 562) so that ``import pipeline.network.osm`` (used by the CLI to
# reject bad arguments at once) does not pay for pandas, osmnx and sumolib.
_EXPORTS = {
    "build_network": "stage", "prepare_network": "stage", "write_prepared": "stage",
    "SUMO_NET_NAME": "stage",
    "network_info": "store", "network_fingerprint": "store", "stored_fingerprint": "store", "metric_crs": "store",
    "segments_frame": "store", "segment_graph": "store", "export_segments": "store",
    "sumo_net_path": "sumo_lookup", "load_sumo_net": "sumo_lookup",
    "sumo_route_for_segments": "sumo_route", "segments_for_sumo_position": "sumo_lookup",
    "SumoPositionMapper": "sumo_lookup",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(f"pipeline.network.{_EXPORTS[name]}"), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'pipeline.network' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))
