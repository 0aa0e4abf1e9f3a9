"""``kerb keys init``: the Ed25519 signing key of the export file (thin layer over pipeline.keys)."""

from __future__ import annotations

from pathlib import Path

import typer

from cli.apps import keys_app
from cli.common import emit


@keys_app.command("init")
def init(out_dir: Path = typer.Option(..., help="Folder for kerb-signing.key (mode 0600) and kerb-signing.pub.")) -> None:
    """Make a new signing key; refuses to overwrite an existing one. The key itself is never printed."""
    from pipeline.keys import init_keys

    emit(init_keys(out_dir))
