"""Entry point of the ``kerb`` command.

Global options ``--db PATH`` and ``--json`` work before and after the subcommand: they are
lifted out of ``argv`` before typer parses it. Bad input (:class:`pipeline.errors.KerbError`)
ends in one line on stderr and exit code 2, never a traceback.
"""

from __future__ import annotations

import sys
from pathlib import Path

import typer

from cli.apps import app
from cli.common import STATE
from pipeline import DEFAULT_DB

# Command modules register their commands on the groups in cli.apps when imported.
from cli import network, ingest, simulate, match, mine, plan, validate, export, runs, nightly, keys, vehicle_run  # noqa: E402,F401,E501


def _lift_global_options(argv: list[str]) -> list[str]:
    """Remove ``--db X`` / ``--db=X`` / ``--json`` from anywhere in argv into :data:`STATE`."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        a = argv[i]
        if a == "--json":
            STATE.json = True
        elif a == "--db":
            if i + 1 >= len(argv):
                sys.stderr.write("kerb: error: --db needs a path\n")
                raise SystemExit(2)
            STATE.db = Path(argv[i + 1])
            i += 1
        elif a.startswith("--db="):
            STATE.db = Path(a.split("=", 1)[1])
        elif a == "--":
            out.extend(argv[i:])
            break
        else:
            out.append(a)
        i += 1
    return out


def main(argv: list[str] | None = None) -> None:
    """Run kerb with ``argv`` (default ``sys.argv[1:]``)."""
    args = _lift_global_options(list(sys.argv[1:] if argv is None else argv))
    try:
        from pipeline.errors import KerbError
    except ImportError:  # pragma: no cover - the package is always importable when installed
        KerbError = RuntimeError  # type: ignore[misc,assignment]
    try:
        app(args=args, prog_name="kerb", standalone_mode=True)
    except KerbError as e:
        sys.stderr.write(f"kerb: error: {e}\n")
        raise SystemExit(getattr(e, "exit_code", 2)) from None
    except KeyboardInterrupt:
        sys.stderr.write("kerb: interrupted\n")
        raise SystemExit(130) from None


@app.callback()
def _root(
    db: Path = typer.Option(DEFAULT_DB, "--db", envvar="KERB_DB", show_envvar=True,
                            help="The DuckDB database (also after the subcommand)."),
    json: bool = typer.Option(False, "--json", help="Machine-readable output (also after the subcommand)."),
) -> None:
    """Decide where a plug-in hybrid drives electric so that its exhaust reaches the fewest people.

    Start with `kerb network build CITY.osm.pbf`, then `kerb nightly --config kerb.toml`
    (see README.md).
    """
    # Both are lifted out of argv by _lift_global_options before typer parses it (so they
    # work after the subcommand too); declared here so that --help lists them.


if __name__ == "__main__":
    main()
