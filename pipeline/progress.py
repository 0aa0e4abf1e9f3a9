"""Progress display for long stages (rich, on stderr so that ``--json`` stdout stays clean)."""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator
from typing import TypeVar

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

T = TypeVar("T")

#: All human-facing chatter goes to stderr.
console = Console(stderr=True)


def _enabled() -> bool:
    # KERB_PROGRESS=0 silences bars (tests, cron logs); a non-terminal stderr gets no live bar.
    return os.environ.get("KERB_PROGRESS", "1") != "0" and console.is_terminal


def track(iterable: Iterable[T], description: str, total: float | None = None) -> Iterator[T]:
    """Iterate over ``iterable`` showing a progress bar on stderr.

    Parameters
    ----------
    iterable : iterable
        The work items.
    description : str
        Shown left of the bar.
    total : float, optional
        Number of items when ``len(iterable)`` is not available.
    """
    if not _enabled():
        yield from iterable
        return
    if total is None and hasattr(iterable, "__len__"):
        total = len(iterable)  # type: ignore[arg-type]
    with Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=console,
        transient=False,
    ) as bar:
        task = bar.add_task(description, total=total)
        for item in iterable:
            yield item
            bar.advance(task)


def step(message: str) -> None:
    """Print one status line on stderr (a stage's phase: "building SUMO net ...")."""
    if os.environ.get("KERB_PROGRESS", "1") != "0":
        console.print(f"[dim]·[/dim] {message}")
