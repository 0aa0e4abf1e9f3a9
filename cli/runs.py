"""``kerb runs``: the run log."""

from __future__ import annotations

import typer

from cli.apps import app
from cli.common import db_path, emit


@app.command("runs")
def runs(
    stage: str = typer.Option(None, help="Only runs of this stage."),
    limit: int = typer.Option(50, help="How many of the newest runs."),
) -> None:
    """The run log: stage, start, end, status, rows in/out."""
    from pipeline.db import connect

    con = connect(db_path(), read_only=True)
    q = "SELECT run_id, stage, started_at, ended_at, status, rows_in, rows_out, params, message FROM runs"
    args: list = []
    if stage:
        q += " WHERE stage = ?"
        args.append(stage)
    q += " ORDER BY run_id DESC LIMIT ?"
    args.append(limit)
    cols = ["run_id", "stage", "started_at", "ended_at", "status", "rows_in", "rows_out", "params", "message"]
    rows = [dict(zip(cols, r)) for r in con.execute(q, args).fetchall()]

    def human(rs):
        from rich.console import Console
        from rich.table import Table

        t = Table("run", "stage", "start", "end", "status", "in", "out", "message")
        for r in rs:
            t.add_row(str(r["run_id"]), r["stage"], str(r["started_at"])[:19], str(r["ended_at"] or "")[:19],
                      r["status"], str(r["rows_in"]), str(r["rows_out"]), (r["message"] or "")[:60])
        Console().print(t)

    emit(rows, human)
