"""OBD-II ingest: polled logs decoded with a PID table into ``obd_values`` and the 1 Hz grid.

``read`` (the log and the PID table), ``pid_expr`` (the safe evaluator of PID equations) and
``stage`` (``kerb ingest obd``).
"""
