"""CLI commands of the match stage (thin layer over pipeline.match)."""

from __future__ import annotations

from cli.apps import app  # noqa: F401
