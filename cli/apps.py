"""The typer application and its command groups; command modules register onto these."""

from __future__ import annotations

import typer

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
