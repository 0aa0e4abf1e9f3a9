"""CLI commands of the nightly stage (thin layer over pipeline.nightly)."""

from __future__ import annotations

from cli.apps import app  # noqa: F401
