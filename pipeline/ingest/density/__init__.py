"""Pedestrian density ingest: d_s per segment and hour into ``pedestrian_density``.

Sources: hourly footfall counters (``footfall``: the counter and location CSVs), SUMO's walkers
(``edgedata``: edgeData XML) or a plain table, spread onto segments by ``stage``
(``kerb ingest density``); or the OpenStreetMap proxy (``osm``: places near each segment,
calibrated against real counters by ``osm_fit``).
"""
