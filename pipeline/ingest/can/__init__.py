"""CAN ingest: candump / ASC / BLF / TRC logs decoded with a DBC onto the 1 Hz signal grid.

``read`` (the logs through python-can, candump through ``candump``'s whole-file parser),
``decode`` (vectorised DBC decoding), ``stage`` (``kerb ingest can``: one file at a time) and
``batch`` (the nightly's path: decoded in parallel, few transactions).
"""
