"""The ``rig`` command. Each command group lives in its own module beside this one and is
registered here; a group appears when it does something."""

from __future__ import annotations

import typer

from rig import __version__
from rig.cli import (
    calib,
    config,
    devices,
    posesets,
    probes,
    qualify,
    records,
    run,
    runs,
    serve,
    sim,
)
from rig.cli.common import RigTyper

app = RigTyper(
    name="rig",
    help="End-of-line calibration station for accelerometer + magnetometer inclinometer probes.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"rig {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(
        False, "--version", callback=_version, is_eager=True, help="Print the version and exit."
    ),
) -> None:
    """End-of-line calibration station for accelerometer + magnetometer inclinometer probes."""


app.command("eol")(run.eol)
app.command("run")(run.run)
app.add_typer(qualify.app, name="qualify")
app.command("procedures")(run.list_procedures)
app.add_typer(runs.app, name="runs")
app.add_typer(records.app, name="records")
app.add_typer(probes.app, name="probes")
app.add_typer(config.app, name="config")
app.add_typer(calib.app, name="calib")
app.add_typer(devices.app, name="devices")
app.add_typer(posesets.app, name="posesets")
app.command("sim")(sim.sim)
app.command("serve")(serve.serve)


def main() -> None:
    app()
