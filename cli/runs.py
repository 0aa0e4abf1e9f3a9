"""``kerb runs``: the run log.

By default the columns fit an 80-column terminal (run, stage, start, end (time of day),
status, rows in/out, each cell on one line); ``--wide`` adds the duration and the run's message
and parameters, ``--json`` prints every field.
"""

from __future__ import annotations

import typer

from cli.apps import app
from cli.common import db_path, emit

COLUMNS = ["run_id", "stage", "started_at", "ended_at", "status", "rows_in", "rows_out", "params", "message"]


def _seconds(r: dict) -> str:
    if r["started_at"] is None or r["ended_at"] is None:
        return ""
    return f"{(r['ended_at'] - r['started_at']).total_seconds():.1f}"


def render(rows: list[dict], wide: bool = False, console=None) -> None:
    """Print the run log as a table (short columns unless ``wide``) on ``console`` (default: stdout)."""
    from rich import box
    from rich.console import Console
    from rich.table import Table

    t = Table(box=box.SIMPLE_HEAD, pad_edge=False, padding=(0, 1))
    for name, justify in (("run", "right"), ("stage", "left"), ("start", "left"), ("end", "left"),
                          ("status", "left"), ("in", "right"), ("out", "right")):
        t.add_column(name, justify=justify, no_wrap=True, overflow="ellipsis")
    if wide:
        t.add_column("s", justify="right", no_wrap=True)
        t.add_column("message", overflow="fold")
        t.add_column("params", overflow="fold")
    for r in rows:
        cells = [str(r["run_id"]), r["stage"], str(r["started_at"])[5:19], str(r["ended_at"] or "")[11:19], r["status"],
                 str(r["rows_in"] if r["rows_in"] is not None else ""), str(r["rows_out"] if r["rows_out"] is not None else "")]
        if wide:
            cells += [_seconds(r), r["message"] or "", r["params"] or ""]
        t.add_row(*cells)
    (console or Console()).print(t)


@app.command("runs")
def runs(
    stage: str = typer.Option(None, help="Only runs of this stage."),
    limit: int = typer.Option(50, help="How many of the newest runs."),
    wide: bool = typer.Option(False, "--wide", help="Also the duration, message and parameters (wider than 80 columns)."),
) -> None:
    """The run log: stage, start, end, status, rows in/out (--wide / --json: everything)."""
    from pipeline.db import connect

    con = connect(db_path(), read_only=True)
    q = f"SELECT {', '.join(COLUMNS)} FROM runs"
    args: list = []
    if stage:
        q += " WHERE stage = ?"
        args.append(stage)
    q += " ORDER BY run_id DESC LIMIT ?"
    args.append(limit)
    rows = [dict(zip(COLUMNS, r)) for r in con.execute(q, args).fetchall()]
    emit(rows, lambda rs: render(rs, wide))
