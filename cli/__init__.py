"""kerb's command line: a thin typer layer over :mod:`pipeline`.

Command modules import :mod:`pipeline` lazily inside each command, so that light commands
(``kerb vehicle lookup``) start without DuckDB, pandas or SUMO.
"""
