"""CLI commands of the network stage (thin layer over pipeline.network)."""

from __future__ import annotations

from cli.apps import app  # noqa: F401
