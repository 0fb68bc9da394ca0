"""What the command modules share: the consoles, loading the station config, reporting
errors (one style, with the right exit code), JSON output, the one way text reaches the
terminal, and the command classes that make every command's help and usage errors look
the same.

Printing: every line goes through ``text``/``say`` (and table cells through ``cell``).
The template is our own rich markup; the values filling its ``{}`` fields — file names,
pose ids, serials, station names, error messages, anything a user, a file or a device
supplied — are inserted as plain text, never read as markup or emoji codes, with control
characters shown as escapes (a file name cannot move the cursor or colour the terminal).
"""

from __future__ import annotations

import errno
import json
import math
import os
import re
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

import typer
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn
from rich.text import Span, Text
from typer._click import Context, Parameter  # typer ≥ 0.26 runs on its own copy of click
from typer._click.exceptions import ClickException, NoArgsIsHelpError, UsageError
from typer.core import TyperCommand, TyperGroup, TyperOption

from rig import config as station_config
from rig import interrupts
from rig.errors import BadInput, RigError

T = TypeVar("T")

# Piped output is never wrapped at 80 columns: lines are as long as their sentence.
PIPE_WIDTH = 200
INTERRUPTED = 130  # the exit code typer gives a command cut by a KeyboardInterrupt


def _console(stderr: bool = False) -> Console:
    """A console for data: no automatic highlighting (a serial's digits are not coloured
    one by one), no wrapping of long lines when the output is not a terminal."""
    out = Console(stderr=stderr, highlight=False, soft_wrap=False)
    if not out.is_terminal and "COLUMNS" not in os.environ:
        out.width = PIPE_WIDTH
        out.soft_wrap = True
    return out


console = _console()
err_console = _console(stderr=True)

STATION_OPTION = typer.Option(
    None, "--station", help="Station config (station.toml); default: the built-in simulated bench."
)
JSON_OPTION = typer.Option(False, "--json", help="Print one JSON object for machines.")
# the options of the procedures' commands (rig eol, run, qualify, thermal, check)
SIM_OPTION = typer.Option(
    False, "--sim", help="Run against a simulated bench in-process (no hardware needed)."
)
SERIAL_OPTION = typer.Option(
    None, "--serial", help="Refuse any probe but this one (PR-nnnnnn)."
)
PROBE_OPTION = typer.Option(
    None, "--probe", help="How to reach the probe: can or serial (default: the station config)."
)
OPERATOR_OPTION = typer.Option(
    None, "--operator", help="Who runs it, for the record (default: the login name)."
)
CUSTOMER_OPTION = typer.Option(
    None, "--customer", help="Whose probe it is (or the work order): on the certificate."
)
# the records' commands (rig runs, rig records)
CENTRAL_OPTION = typer.Option(
    False, "--central", help="The whole line's, from the central store ([records] central)."
)
STATION_NAME_OPTION = typer.Option(
    None, "--station-name", help="With --central: only this station's runs (its config's name)."
)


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


# a run's outcome in the terminal: FAIL judges the unit (red), ERROR is the station's
# (magenta, as the operator page's purple), never the same colour
STATUS_STYLES = {
    "pass": "green", "fail": "red", "error": "magenta", "aborted": "yellow",
    "interrupted": "yellow",
}


def plural(n: int, word: str, words: str | None = None) -> str:
    """"1 run", "2 runs" (``words``: an irregular plural)."""
    return f"{n} {word if n == 1 else words or word + 's'}"


def cell(value: object) -> Text:
    """A table cell (or a title) holding ``value`` as plain text."""
    return text("{}", value)


def say(template: str, *values: object, err: bool = False, **options: Any) -> None:
    """Print one ``text(template, *values)`` line on stdout (``err``: stderr).
    Numbers in it are not recoloured: the markup decides every colour."""
    options.setdefault("highlight", False)
    (err_console if err else console).print(text(template, *values), **options)


def print_error(message: object) -> None:
    """The one error style of every command: ``error: <message>`` on stderr, the message
    printed as it is (never read as markup), on one line however long."""
    say("[bold red]error:[/] {}", message, err=True, soft_wrap=True)


class _FlagsWithoutMetavar:
    """An on/off flag takes no value, so its help shows none (typer would show <bool>)."""

    def get_params(self, ctx: Context) -> list[Parameter]:
        params = super().get_params(ctx)  # type: ignore[misc]
        for param in params:
            if isinstance(param, TyperOption) and param.is_flag and param.metavar is None:
                param.metavar = ""
        return params


class RigCommand(_FlagsWithoutMetavar, TyperCommand):
    pass


class RigGroup(_FlagsWithoutMetavar, TyperGroup):
    def main(self, *args: Any, standalone_mode: bool = True, **kwargs: Any) -> Any:
        """Usage errors in the same style as the station's errors (not a box)."""
        if not standalone_mode:
            return super().main(*args, standalone_mode=False, **kwargs)
        try:
            code = super().main(*args, standalone_mode=False, **kwargs)
        except NoArgsIsHelpError as exc:
            sys.exit(exc.exit_code)  # typer has printed the help
        except ClickException as exc:
            hint = ""
            if isinstance(exc, UsageError) and exc.ctx is not None:
                hint = f" (see: {exc.ctx.command_path} --help)"
            print_error(exc.format_message() + hint)
            sys.exit(exc.exit_code)
        except typer.Abort:
            print_error("aborted")
            sys.exit(1)
        except Exception as exc:  # a disk that cannot take a write: said, never a traceback
            problem = _disk_failure(exc)
            if problem is None:
                raise
            print_error(problem)
            sys.exit(3)
        if code == INTERRUPTED:  # typer's answer to a KeyboardInterrupt: a signal's
            given = kwargs.get("args", args[0] if args else None)
            sys.exit(interrupts.answer(sys.argv[1:] if given is None else list(given)))
        sys.exit(code if isinstance(code, int) else 0)


_DISK_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EIO)
_SQLITE_DISK = ("disk is full", "readonly database", "disk I/O error", "unable to open")


def _disk_failure(exc: BaseException) -> str | None:
    """What a person reads of a write a full, read-only or failing disk refused, where no
    command caught it (the records' own writes say more, as RecordsError): None for any
    other exception, which is a bug and keeps its traceback."""
    if isinstance(exc, OSError) and exc.errno in _DISK_ERRNOS:
        where = f" {exc.filename}" if exc.filename else ""
        return (f"cannot write{where}: {exc.strerror or exc} (the disk is full, read-only or "
                "failing: free some space on it, or tell the line engineer)")
    if type(exc).__module__ == "sqlite3" and any(w in str(exc) for w in _SQLITE_DISK):
        return (f"a database could not be written ({exc}): the disk is full, read-only or "
                "failing: free some space on it, or tell the line engineer")
    return None


class RigTyper(typer.Typer):
    """typer.Typer whose commands are ``RigCommand``s."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(cls=RigGroup, rich_markup_mode="markdown", **kwargs)

    def command(self, *args: Any, **kwargs: Any) -> Any:
        kwargs.setdefault("cls", RigCommand)
        return super().command(*args, **kwargs)


def command_group(help: str) -> typer.Typer:
    """A ``rig`` command group; markdown help, so docstrings wrap as prose."""
    return RigTyper(help=help, no_args_is_help=True)


def load_station(path: Path | None) -> station_config.StationConfig:
    with exits_on_error():
        return station_config.load(path)


@contextmanager
def exits_on_error() -> Iterator[None]:
    """Turn the station's errors into a message on stderr and their exit code."""
    try:
        yield
    except RigError as exc:
        print_error(exc)
        raise typer.Exit(exc.exit_code) from None


@contextmanager
def calibrator_input() -> Iterator[None]:
    """The calibrator's refusals are bad input: exit 2 with the message on stderr."""
    from calib.errors import CalibrationError  # calib: only for the commands that fit

    with exits_on_error():
        try:
            yield
        except CalibrationError as exc:
            raise BadInput(str(exc)) from exc


def fixed(value: float | None, spec: str = ".4f") -> str:
    """A number in a table: ``spec``, or — when there is none (None, NaN, infinite)."""
    return "—" if value is None or not math.isfinite(value) else format(value, spec)


@contextmanager
def counted_progress(
    what: str, total: int | None, quiet: bool
) -> Iterator[Callable[[int, int], None]]:
    """A transient bar on stderr ("simulated probe 3/100"), none for --json; yields the
    callback a bench reports to with (done, total)."""
    with Progress(TextColumn(f"{what} {{task.completed}}/{{task.total}}"), BarColumn(),
                  TimeRemainingColumn(), console=err_console, transient=True,
                  disable=quiet) as progress:
        task = progress.add_task(what, total=total)
        yield lambda done, n: progress.update(task, completed=done, total=n)


def guarded(fn: Callable[[], T]) -> T:
    with exits_on_error():
        return fn()


def print_json(doc: Any) -> None:
    """The command's one JSON answer (after it, a signal changes nothing)."""
    from calib.model import json_safe  # numpy: only for the commands that print JSON

    interrupts.answered()
    sys.stdout.write(json.dumps(json_safe(doc), indent=2, allow_nan=False) + "\n")
