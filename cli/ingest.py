"""CLI commands of the ingest stage (thin layer over pipeline.ingest)."""

from __future__ import annotations

from cli.apps import app  # noqa: F401
