"""CLI commands of the nightly stage (thin layer over pipeline.nightly)."""

from __future__ import annotations

from pathlib import Path

import typer

from cli.apps import app
from cli.common import db_path, emit


@app.command("nightly")
def nightly(
    config: Path = typer.Option(Path("kerb.toml"), "--config", help="The batch configuration (see kerb.example.toml)."),
    workers: int = typer.Option(1, "--workers", min=1, help="Dask workers for the stages that distribute (match, mine, plan; one local cluster for the batch); 1 = serial."),
    scheduler: str = typer.Option(None, "--scheduler", help="Address of an existing Dask scheduler (tcp://host:8786)."),
) -> None:
    """One incremental batch: ingest new files, match, mine, plan, validate a sample, export what changed."""
    from pipeline.nightly.batch import run_nightly

    out = run_nightly(config, db_path(), workers=workers, scheduler=scheduler)

    def human(r):
        for step, v in r["steps"].items():
            print(f"{step:9s} {v if isinstance(v, str) else 'done: ' + ', '.join(map(str, v)) if isinstance(v, dict) else v}")
        print(f"snapshot  {r['snapshot']}")
        print(f"exports   {r['export_dir']}")
        print(f"wall      {r['wall_s']} s")
        for w in r.get("warnings", []):
            print(f"warning   {w}")
        for e in r.get("errors", []):
            print(f"error     {e}")

    emit(out, human)
    if out.get("errors"):
        raise typer.Exit(1)
