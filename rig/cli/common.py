"""What the command modules share: loading the station config, reporting errors with the
right exit code, JSON output."""

from __future__ import annotations

import json
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

import typer
from rich.console import Console

from calib.model import json_safe
from rig import config as station_config
from rig.errors import RigError

T = TypeVar("T")

console = Console()
err_console = Console(stderr=True)

STATION_OPTION = typer.Option(
    None, "--station", help="Station config (station.toml); default: the built-in simulated bench."
)
JSON_OPTION = typer.Option(False, "--json", help="Print one JSON object for machines.")


def command_group(help: str) -> typer.Typer:
    """A ``rig`` command group; markdown help, so docstrings wrap as prose."""
    return typer.Typer(help=help, no_args_is_help=True, rich_markup_mode="markdown")


def load_station(path: Path | None) -> station_config.StationConfig:
    with exits_on_error():
        return station_config.load(path)


@contextmanager
def exits_on_error() -> Iterator[None]:
    """Turn the station's errors into a message on stderr and their exit code."""
    try:
        yield
    except RigError as exc:
        err_console.print(f"[bold red]error:[/] {exc}", highlight=False, soft_wrap=True)
        raise typer.Exit(exc.exit_code) from None


def guarded(fn: Callable[[], T]) -> T:
    with exits_on_error():
        return fn()


def print_json(doc: Any) -> None:
    sys.stdout.write(json.dumps(json_safe(doc), indent=2, allow_nan=False) + "\n")
