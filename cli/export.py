"""CLI commands of the export stage (thin layer over pipeline.export)."""

from __future__ import annotations

from cli.apps import app  # noqa: F401
