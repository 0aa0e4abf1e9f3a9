"""kerb pipeline: one module per stage, in data-flow order.

network -> ingest -> match -> mine -> plan -> validate -> export

Each stage is a function from DuckDB tables to DuckDB tables. Stages open no connections of
their own: they receive a ``duckdb.DuckDBPyConnection`` from :mod:`pipeline.db` and record
themselves in the ``runs`` table through :func:`pipeline.db.stage_run`.
"""

from pathlib import Path

__all__ = ["__version__", "DATA_DIR", "DEFAULT_DB"]
__version__ = "0.1.0"

#: The database when neither ``--db`` nor ``KERB_DB`` names one, relative to the working folder.
#: Defined here rather than in :mod:`pipeline.db` so that the CLI shows it without importing DuckDB.
DEFAULT_DB = Path("data") / "kerb.duckdb"

#: The files the repository ships (the DBC and signal map, the fitted OSM density profile),
#: found from the package itself so that moving a module cannot lose them.
DATA_DIR = Path(__file__).resolve().parent.parent / "data"
