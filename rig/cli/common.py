"""What the command modules share: loading the station config, reporting errors with the
right exit code, JSON output, and the one way text reaches the terminal.

Printing: every line goes through ``text``/``say`` (and table cells through ``cell``).
The template is our own rich markup; the values filling its ``{}`` fields — file names,
pose ids, serials, station names, error messages, anything a user, a file or a device
supplied — are inserted as plain text, never read as markup or emoji codes, with control
characters shown as escapes (a file name cannot move the cursor or colour the terminal).
"""

from __future__ import annotations

import json
import re
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

import typer
from rich.console import Console
from rich.text import Span, Text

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


_FIELD = "\x00"  # stands for a value while the template is parsed; no template has it
_CONTROL = re.compile(r"[\x00-\x08\x0b-\x1f\x7f-\x9f]")


def _shown(value: object) -> str:
    return _CONTROL.sub(lambda m: f"\\x{ord(m.group()):02x}", str(value))


def text(template: str, *values: object) -> Text:
    """Rich text from our markup ``template``, its ``{}`` fields filled with ``values``
    as plain text (each takes the style of the markup around its field).

    ``text("[red]{}[/]: no such file", path)`` prints ``path`` literally, brackets,
    backslashes and all. Literal braces in a template are written ``{{`` and ``}}``."""
    parts = template.replace("{{", "\x01").replace("}}", "\x02").split("{}")
    if len(parts) != len(values) + 1 or any(c in p for p in parts for c in "{}" + _FIELD):
        raise ValueError(f"template {template!r} does not have {len(values)} {{}} fields")
    marked = Text.from_markup(_FIELD.join(parts).replace("\x01", "{").replace("\x02", "}"),
                              emoji=False)
    plain = marked.plain
    cuts = [i for i, c in enumerate(plain) if c == _FIELD]
    pieces = marked.divide(x for i in cuts for x in (i, i + 1))
    out, fill = Text(style=marked.style), iter(values)
    for piece in pieces:
        if piece.plain == _FIELD:
            value = _shown(next(fill))
            styles = [piece.style, *(s.style for s in piece.spans)]
            out.append_text(Text(value, spans=[Span(0, len(value), s) for s in styles if s]))
        else:
            out.append_text(piece)
    return out


def cell(value: object) -> Text:
    """A table cell (or a title) holding ``value`` as plain text."""
    return text("{}", value)


def say(template: str, *values: object, err: bool = False, **options: Any) -> None:
    """Print one ``text(template, *values)`` line on stdout (``err``: stderr).
    Numbers in it are not recoloured: the markup decides every colour."""
    options.setdefault("highlight", False)
    (err_console if err else console).print(text(template, *values), **options)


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
        say("[bold red]error:[/] {}", exc, err=True, soft_wrap=True)
        raise typer.Exit(exc.exit_code) from None


def guarded(fn: Callable[[], T]) -> T:
    with exits_on_error():
        return fn()


def print_json(doc: Any) -> None:
    sys.stdout.write(json.dumps(json_safe(doc), indent=2, allow_nan=False) + "\n")
