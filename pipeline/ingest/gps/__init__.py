"""GPS ingest: fixes from CSV, GPX, Parquet, SUMO FCD and VED files into ``gps_points``.

``read`` (the readers, auto-detected format), ``fixes`` (the rules a fix must pass), ``ved`` and
``fcd`` (two dataset layouts), ``stage`` (``kerb ingest gps``: one file at a time) and ``batch``
(the nightly's path: many files parsed in parallel, one transaction).
"""
