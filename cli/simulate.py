"""CLI commands of the simulate stage (thin layer over pipeline.simulate)."""

from __future__ import annotations

from cli.apps import app  # noqa: F401
