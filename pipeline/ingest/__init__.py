"""Ingest stage: GPS, CAN, OBD-II and pedestrian-density files into validated, trip-split tables.

One sub-package a source, each with its readers and its ``stage`` (the ``kerb ingest`` command's
function): ``gps``, ``can``, ``obd``, ``density``. They share a small core: ``files``
(idempotency, quarantine rows), ``textio`` (capped streams, row-numbered CSV), ``xmlio``
(bounded XML events), ``timestamps`` (times -> epoch µs), ``signals`` (the signal map),
``resample`` (the 1 Hz grid), ``trips`` (trip splitting) and ``per_file`` (the per-file loop).
"""
