"""What every command shares: the global options, output, and error handling."""

from __future__ import annotations

import json
import math
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from pipeline import DEFAULT_DB


@dataclass
class GlobalState:
    """Values of the global options ``--db`` and ``--json``."""

    db: Path
    json: bool = False


STATE = GlobalState(db=Path(os.environ.get("KERB_DB", str(DEFAULT_DB))))


def _jsonable(o: Any) -> Any:
    if isinstance(o, float) and (math.isnan(o) or math.isinf(o)):
        return None
    if isinstance(o, dict):
        return {str(k): _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if hasattr(o, "item") and callable(o.item):  # numpy scalars
        return _jsonable(o.item())
    if isinstance(o, Path):
        return str(o)
    if hasattr(o, "isoformat"):
        return o.isoformat()
    return o


def emit(result: Any, human: Callable[[Any], None] | None = None) -> None:
    """Print a command's result: JSON with ``--json``, else the human rendering.

    Parameters
    ----------
    result : dict or list
        The machine-readable result.
    human : callable, optional
        Renders ``result`` for a person; defaults to ``key: value`` lines.
    """
    if STATE.json:
        sys.stdout.write(json.dumps(_jsonable(result), indent=2, sort_keys=False) + "\n")
        return
    if human is not None:
        human(result)
        return
    if isinstance(result, dict):
        width = max((len(str(k)) for k in result), default=0)
        for k, v in result.items():
            print(f"{str(k).ljust(width)}  {v}")
    else:
        print(result)


def fail(message: str, code: int = 2) -> None:
    """Print one error line on stderr and exit non-zero."""
    sys.stderr.write(f"kerb: error: {message}\n")
    raise SystemExit(code)


def db_path() -> Path:
    """The database chosen with ``--db`` / ``KERB_DB``."""
    return STATE.db
