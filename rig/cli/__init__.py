"""The ``rig`` command. Each command group lives in its own module beside this one and is
registered here; a group appears when it does something.

The commands are imported when one of them runs (or its own help is asked for): `rig
--version`, `rig --help` and a light command such as `rig runs list` load no numerics and
no device stacks (scipy alone takes a second or two to import). ``COMMANDS`` names each
command's module and what `rig --help` says of it — the first paragraph of its own help,
which a test holds them to.
"""

from __future__ import annotations

import difflib
import functools
import importlib
from typing import Any

import typer
from typer._click import Command, Context, HelpFormatter
from typer._click.exceptions import UsageError

from rig import __version__
from rig.cli.common import RigCommand, RigGroup, RigTyper

# name → (module in rig.cli, its attribute: a command function or a command group's Typer,
# the first paragraph of its help); in the order `rig --help` lists them
COMMANDS: dict[str, tuple[str, str, str]] = {
    "eol": ("run", "eol", "The whole end-of-line calibration of the probe in the fixture: "
            "identify → capture → fit → verify → write, recorded with a report."),
    "thermal": ("run", "thermal", "Temperature calibration of the probe in the thermal "
                "sleeve: tours along one sweep over the range of [thermal] (or, --method "
                "plateaus, a tour at each temperature), the coefficients as polynomials in "
                "temperature, verified at each validation temperature, written "
                "as a layout-2 block; the sleeve is left off."),
    "run": ("run", "run", "Run one procedure alone. fit, verify and write take an earlier "
            "run's artifacts (--run) and make a new run that names the run it came from."),
    "procedures": ("run", "list_procedures", "The procedures `rig run` can run."),
    "sim": ("sim", "sim", "Run the simulated bench (the RS-3 stand and the thermal sleeve on "
            "one Modbus bus, the INC-3AM probe) until Ctrl-C, printing its endpoints."),
    "serve": ("serve", "serve", "Run the station daemon: it holds the station (a second `rig "
              "serve` or `rig eol` is refused), watches the fixture, runs one procedure at a "
              "time, and serves the API (/openapi.json), the event stream (/api/events) and "
              "the operator page (/). SIGTERM or Ctrl-C stop it cleanly: a run in progress "
              "is aborted and recorded."),
    "qualify": ("qualify", "app", "Qualify the station with its master probe; its state; a "
                "gauge study."),
    "check": ("check", "app", "Check the station with its check standard between "
              "qualifications; what a check detects."),
    "runs": ("runs", "app", "List and show run records, and their trends across units."),
    "users": ("users", "app", "The station's accounts: who signs in at the page, with which "
              "roles, and who signs releases."),
    "records": ("records", "app", "The station's records and the line's central store "
                "(PostgreSQL)."),
    "probes": ("probes", "app", "A probe's history across the line."),
    "config": ("config", "app", "Validate and show the station config."),
    "calib": ("calib", "app", "Fit calibration coefficients from captures, check them, "
              "benchmark the methods."),
    "devices": ("devices", "app", "Check and exercise the station's devices."),
    "posesets": ("posesets", "app", "Design pose sets for information and stand time; show "
                 "what a set gives."),
}


@functools.cache
def load(name: str) -> Command:
    """The command ``name``, its module imported."""
    module, attribute, _ = COMMANDS[name]
    found = getattr(importlib.import_module(f"rig.cli.{module}"), attribute)
    if isinstance(found, typer.Typer):  # a group, even of one command (as add_typer made)
        command: Command = typer.main.get_group(found)
    else:
        holder = RigTyper()
        holder.command(name)(found)
        command = typer.main.get_command(holder)
    command.name = name
    return command


class LazyGroup(RigGroup):
    """The root command: a command is loaded when it is run; the root's help lists them all
    from ``COMMANDS`` without loading any."""

    _listing = False

    def list_commands(self, ctx: Context) -> list[str]:
        return list(COMMANDS)

    def get_command(self, ctx: Context, cmd_name: str) -> Command | None:
        if cmd_name not in COMMANDS:
            return None
        if self._listing:
            return RigCommand(cmd_name, help=COMMANDS[cmd_name][2])  # its words only
        return load(cmd_name)

    def resolve_command(self, ctx: Context, args: list[str]) -> Any:
        """A mistyped command gets the commands it may have meant (typer suggests only
        from the commands loaded already, and this group loads none until one runs)."""
        try:
            return super().resolve_command(ctx, args)
        except UsageError as exc:
            matches = difflib.get_close_matches(args[0], list(COMMANDS)) if args else []
            if matches and "Did you mean" not in exc.message:
                exc.message = (f"{exc.message.rstrip('.')}. Did you mean "
                               f"{', '.join(repr(m) for m in matches)}?")
            raise

    def format_help(self, ctx: Context, formatter: HelpFormatter) -> None:
        self._listing = True
        try:
            super().format_help(ctx, formatter)
        finally:
            self._listing = False


app = typer.Typer(
    name="rig",
    help="End-of-line calibration station for accelerometer + magnetometer inclinometer probes.",
    cls=LazyGroup,
    rich_markup_mode="markdown",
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


def main() -> None:
    app()

