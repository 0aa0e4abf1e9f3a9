"""CLI commands of the plan stage (thin layer over pipeline.plan)."""

from __future__ import annotations

from cli.apps import app  # noqa: F401
