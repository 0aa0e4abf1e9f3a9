"""Checksums of every table in a kerb database: ``python -m bench.tables [DB]`` (default ``data/kerb.duckdb``).

One line a table: its name and :func:`pipeline.nightly.state.table_checksums`' fingerprint (row
count and an ordered hash of its rows, the run log and volatile columns left out: the same
fingerprints the kill tests compare). Two databases with the same lines hold the same rows, so
``make demo`` before and after a change, each followed by this, shows whether a refactor changed
what the pipeline writes. ``--json`` prints the same as one object.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import duckdb

from pipeline.nightly.state import table_checksums

from pipeline import DEFAULT_DB

DEMO_DB = Path(__file__).resolve().parents[1] / DEFAULT_DB


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.tables", description=__doc__.splitlines()[0])
    ap.add_argument("db", nargs="?", default=str(DEMO_DB), help="the database (default: the demo's)")
    ap.add_argument("--json", action="store_true", help="one JSON object instead of lines")
    args = ap.parse_args(argv)
    if not Path(args.db).is_file():
        print(f"bench.tables: error: {args.db}: no such database (run `make demo` first)", file=sys.stderr)
        return 2
    con = duckdb.connect(args.db, read_only=True)
    try:
        sums = table_checksums(con)
    finally:
        con.close()
    if args.json:
        print(json.dumps(sums, indent=2, sort_keys=True))
    else:
        for name, fp in sums.items():
            print(f"{name:28s} {fp}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
