"""kerb pipeline: one module per stage, in data-flow order.

network -> ingest -> match -> mine -> plan -> validate -> export

Each stage is a function from DuckDB tables to DuckDB tables. Stages open no connections of
their own: they receive a ``duckdb.DuckDBPyConnection`` from :mod:`pipeline.db` and record
themselves in the ``runs`` table through :func:`pipeline.db.stage_run`.
"""

__all__ = ["__version__"]
__version__ = "0.1.0"
