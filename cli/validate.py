"""CLI commands of the validate stage (thin layer over pipeline.validate)."""

from __future__ import annotations

from cli.apps import app  # noqa: F401
