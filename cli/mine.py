"""CLI commands of the mine stage (thin layer over pipeline.mine)."""

from __future__ import annotations

from cli.apps import app  # noqa: F401
