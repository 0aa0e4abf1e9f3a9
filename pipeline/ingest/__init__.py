"""Ingest stage: GPS, CAN and OBD-II files into validated, trip-split tables.

Modules: ``files`` (hashing, idempotency, quarantine), ``gps`` (GPS readers), ``validate``
(fix validation), ``can`` (CAN logs), ``signals`` (signal map), ``obd`` (polled OBD-II logs),
``pid_expr`` (safe PID equation evaluator), ``trips`` (trip splitting).
"""
