"""``rig config``: validate a station config and show every setting's effective value."""

from __future__ import annotations

from pathlib import Path

import typer

from rig.cli.common import STATION_OPTION, command_group, exits_on_error, load_station, say
from rig.config import to_toml

app = command_group("Validate and show the station config.")


@app.command("show")
def show(station: Path = STATION_OPTION) -> None:
    """Validate the station config (exit 2 naming the file, key and problem if it is
    wrong) and print it whole, defaults included, as station.toml text."""
    config = load_station(station)
    if config.records.central:  # libpq's own check of the central store's URL
        from rig.records.central import Settings

        with exits_on_error():
            Settings.of(config)
    say("[green]{}: valid[/]", config.source, err=True, soft_wrap=True)
    typer.echo(to_toml(config), nl=False)
