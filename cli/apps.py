"""The typer application and its command groups; command modules register onto these."""

from __future__ import annotations

import typer
from typer import core as _typer_core


def _click_style_type(self, ctx) -> str | None:
    """Help shows a value's type the way click does (``--db PATH``, ``--limit INTEGER``) and
    nothing after a flag: typer 0.29 prints ``<bool>`` after every flag, ``--help`` included,
    and ``<str>`` / ``<int>`` for values, which reads like a syntax to type in."""
    if getattr(self, "is_flag", False) or getattr(self, "count", False):
        return None
    if self.metavar is not None:
        return self.metavar
    label = self.display_type(ctx).strip("<>")
    if self.type_descriptor.is_choice:
        return f"[{label}]"
    if label.startswith("list[") and label.endswith("]"):
        label = label[5:-1]
    name = _CLICK_NAMES.get(label, label.upper())
    return name + ("..." if self.nargs != 1 else "")


#: typer's type labels -> click's metavars.
_CLICK_NAMES = {"str": "TEXT", "int": "INTEGER", "float": "FLOAT", "path": "PATH", "file": "PATH",
                "directory": "DIR", "bool": "BOOLEAN", "int range": "INTEGER RANGE", "float range": "FLOAT RANGE"}


def _click_usage_name(self) -> str:
    """``NAME`` / ``[NAME]`` / ``NAME...`` in the usage line (typer 0.29 writes ``{NAME}``)."""
    name = self.display_name_raw
    name = name if self.required else f"[{name}]"
    return name + ("..." if self.nargs != 1 else "")


_typer_core.TyperOption.display_type_rich = _click_style_type
_typer_core.TyperArgument.display_type_rich = _click_style_type
# Arguments are named in capitals in the usage line, as click does (``kerb network build OSM_FILE``).
_typer_core.TyperArgument.display_name_raw = property(lambda self: self.metavar or self.name.upper())
_typer_core.TyperArgument._usage_display_name = _click_usage_name

app = typer.Typer(
    name="kerb",
    help="Pedestrian-aware EV-mode scheduling for plug-in hybrids.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
network_app = typer.Typer(help="Road network from OpenStreetMap.", no_args_is_help=True)
ingest_app = typer.Typer(help="Bring GPS, CAN, OBD and pedestrian files into the database.", no_args_is_help=True)
simulate_app = typer.Typer(help="Drive-history simulator (SUMO).", no_args_is_help=True)
schedule_app = typer.Typer(help="Query precomputed schedules.", no_args_is_help=True)
vehicle_app = typer.Typer(help="What the car does with an exported schedule file.", no_args_is_help=True)
keys_app = typer.Typer(help="Signing keys of the export file.", no_args_is_help=True)

app.add_typer(network_app, name="network")
app.add_typer(ingest_app, name="ingest")
app.add_typer(simulate_app, name="simulate")
app.add_typer(schedule_app, name="schedule")
app.add_typer(vehicle_app, name="vehicle")
app.add_typer(keys_app, name="keys")
