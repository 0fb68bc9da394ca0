"""``rig eol``, ``rig run PROCEDURE`` and ``rig procedures``: run the station's procedures
with a live progress display, Ctrl-C / SIGTERM as a safe abort, and the outcome as the exit
code (0 pass, 1 fail, 2 bad input or config, 3 device error, 4 aborted)."""

from __future__ import annotations

import contextlib
import dataclasses
import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table
from rich.text import Text

import procedures
from calib.fit import METHODS
from rig.cli.common import (
    JSON_OPTION,
    STATION_OPTION,
    cell,
    console,
    err_console,
    exits_on_error,
    load_station,
    print_json,
    say,
    text,
)
from rig.config import StationConfig
from rig.devices import validate_serial
from rig.records import validate_run_id
from rig.runner import Event, RunOptions, RunResult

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
METHOD_OPTION = typer.Option(
    None, "--method", help="Calibration method: two-stage or paper (default: the station config)."
)


@contextlib.contextmanager
def cancel_on_signals() -> Iterator[threading.Event]:
    """Ctrl-C and SIGTERM ask the run to abort safely (the stand is stopped, the run
    recorded); a second Ctrl-C interrupts at once."""
    cancel = threading.Event()

    def handler(signum: int, frame: Any) -> None:
        if cancel.is_set():
            raise KeyboardInterrupt
        cancel.set()
        say("[yellow]{}: aborting the run safely…[/]", signal.Signals(signum).name, err=True)

    previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield cancel
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


class ProgressView:
    """Shows the runner's events: a bar per capture (pose k of n, time left), step lines."""

    def __init__(self, console: Console = err_console) -> None:
        self.progress = Progress(
            TextColumn("{task.description}", markup=False), BarColumn(), MofNCompleteColumn(),
            TextColumn("{task.fields[pose]}", markup=False), TimeRemainingColumn(),
            console=console,
            transient=False,
        )
        self.tasks: dict[str, Any] = {}

    def __call__(self, event: Event) -> None:
        data = event.data
        if event.kind == "progress":
            task = self.tasks.get(data["step"])
            if task is None:
                task = self.tasks[data["step"]] = self.progress.add_task(
                    f"{data['step']:>8}", total=data["n"], pose=""
                )
            self.progress.update(task, completed=data["k"], pose=data["pose"])
        elif event.kind == "step_started":
            self.print(text("[bold]▶ {}[/]", data["step"]))
        elif event.kind == "step_ended" and data["status"] != "pass":
            colour = "yellow" if data["status"] == "aborted" else "red"
            reason = (data.get("error") or {}).get("message", "")
            line = text(f"[{colour}]  {{}}: {{}}[/] {{}}", data["step"], data["status"], reason)
            self.print(line)
        elif event.kind == "message":
            self.print(text("  {}", data["text"]))

    def print(self, line: Text) -> None:
        self.progress.console.print(line, highlight=False)


def _with_probe_interface(config: StationConfig, interface: str | None) -> StationConfig:
    if interface is None:
        return config
    if interface not in ("can", "serial"):
        raise typer.BadParameter("expected can or serial", param_hint="--probe")
    return dataclasses.replace(config, probe=dataclasses.replace(config.probe, interface=interface))


def _check_method(method: str | None) -> str | None:
    if method is not None and method not in METHODS:
        raise typer.BadParameter(f"expected one of {', '.join(METHODS)}", param_hint="--method")
    return method


def _launch(options: RunOptions, config: StationConfig, sim: bool, as_json: bool) -> None:
    started = time.monotonic()
    view = None if as_json else ProgressView()
    with exits_on_error(), cancel_on_signals() as cancel:
        if view is None:
            result = procedures.execute(
                options, config, sim=sim, cancel=cancel, on_note=_print_note
            )
        else:
            with view.progress:
                result = procedures.execute(
                    options, config, sim=sim, cancel=cancel, on_event=view, on_note=_print_note
                )
    wall_s = time.monotonic() - started
    if as_json:
        print_json(_result_json(result, wall_s))
    else:
        _print_result(result, config, wall_s)
    raise typer.Exit(result.exit_code)


def _print_note(line: str) -> None:
    """What reconciling the records found (on stderr, so --json output stays one object)."""
    say("[yellow]records: {}[/]", line, err=True, soft_wrap=True)


def _result_json(result: RunResult, wall_s: float) -> dict[str, Any]:
    summary = result.record.get("summary") or {}
    return {
        "run_id": result.run_id,
        "procedure": result.record["procedure"],
        "serial": (result.record.get("probe") or {}).get("serial"),
        "verdict": result.status,
        "exit_code": result.exit_code,
        "error": result.error,
        "max_inc_err_deg": summary.get("max_inc_err_deg"),
        "max_tf_err_deg": summary.get("max_tf_err_deg"),
        "max_az_err_deg": summary.get("max_az_err_deg"),
        "cycle_time_s": summary.get("cycle_time_s"),
        "kinematic_bound_s": summary.get("kinematic_bound_s"),
        "modbus_requests_per_move": summary.get("modbus_requests_per_move"),
        "wall_time_s": round(wall_s, 2),
        "timing_s": result.record.get("timing_s"),
        "coefficients_written": summary.get("coefficients_written", False),
        "coefficients_crc": summary.get("coefficients_crc"),
        "parent_run": result.record.get("parent_run"),
        "run_dir": str(result.run_dir),
        "report": str(result.run_dir / "report.html"),
    }


def _print_result(result: RunResult, config: StationConfig, wall_s: float) -> None:
    doc = _result_json(result, wall_s)
    colour = {"pass": "green", "fail": "red", "error": "red"}.get(result.status, "yellow")
    say(
        f"[bold {colour}]{{}}[/]  {{}}  probe {{}}  run {{}}",
        result.status.upper(), doc["procedure"], doc["serial"] or "unidentified", result.run_id,
    )
    if result.error:
        say(f"[{colour}]{{}}[/]", result.error)
    limits = config.limits
    table = Table("", "max error", "limit", show_header=True, box=None)
    for name, key, limit in (
        ("INC", "max_inc_err_deg", limits.inclination_deg),
        ("TF", "max_tf_err_deg", limits.toolface_deg),
        ("AZ", "max_az_err_deg", limits.azimuth_deg),
    ):
        if doc[key] is not None:
            ok = doc[key] <= limit
            table.add_row(
                name, text(f"[{'green' if ok else 'red'}]{{}}°[/]", f"{doc[key]:.4f}"),
                cell(f"±{limit:g}°"),
            )
    if table.row_count:
        console.print(table)
    if doc["cycle_time_s"] is not None:
        where = ", ".join(f"{k} {v:.1f} s" for k, v in (doc["timing_s"] or {}).items())
        say("cycle time {} s ({}); wall {} s", f"{doc['cycle_time_s']:.1f}", where, f"{wall_s:.1f}")
    if result.record["procedure"] in ("eol", "write"):
        written = (f"written, CRC 0x{doc['coefficients_crc']:08X}" if doc["coefficients_written"]
                   else "NOT written: the probe keeps its previous calibration")
        say("coefficients {}", written)
    say("record {}", result.run_dir)
    say("report {}", doc["report"])


def eol(
    sim: bool = SIM_OPTION,
    station: Path = STATION_OPTION,
    serial: str = SERIAL_OPTION,
    probe: str = PROBE_OPTION,
    method: str = METHOD_OPTION,
    operator: str = OPERATOR_OPTION,
    as_json: bool = JSON_OPTION,
) -> None:
    """The whole end-of-line calibration of the probe in the fixture:
    identify → capture → fit → verify → write, recorded with a report."""
    config = _with_probe_interface(load_station(station), probe)
    with exits_on_error():
        expected = None if serial is None else validate_serial(serial, "--serial")
    options = RunOptions(
        "eol", expected_serial=expected, method=_check_method(method), requested_by=operator
    )
    _launch(options, config, sim, as_json)


def run(
    procedure: str = typer.Argument(..., help="One of `rig procedures`."),
    run_id: str = typer.Option(None, "--run", help="Work on the artifacts of this earlier run."),
    sim: bool = SIM_OPTION,
    station: Path = STATION_OPTION,
    serial: str = SERIAL_OPTION,
    probe: str = PROBE_OPTION,
    method: str = METHOD_OPTION,
    offline: bool = typer.Option(
        False, "--offline", help="verify: use the saved validation captures, no devices."
    ),
    operator: str = OPERATOR_OPTION,
    as_json: bool = JSON_OPTION,
) -> None:
    """Run one procedure alone. fit, verify and write take an earlier run's artifacts
    (--run) and make a new run that names the run it came from."""
    config = _with_probe_interface(load_station(station), probe)
    with exits_on_error():
        procedures.get(procedure)
        options = RunOptions(
            procedure,
            expected_serial=None if serial is None else validate_serial(serial, "--serial"),
            method=_check_method(method),
            parent_run=None if run_id is None else validate_run_id(run_id),
            offline=offline,
            requested_by=operator,
        )
    _launch(options, config, sim, as_json)


def list_procedures(as_json: bool = JSON_OPTION) -> None:
    """The procedures `rig run` can run."""
    rows = [
        {
            "name": p.name, "summary": p.summary, "stand": p.stand, "probe": p.probe,
            "needs_run": p.parent == "required",
        }
        for p in procedures.PROCEDURES.values()
    ]
    if as_json:
        print_json(rows)
        return
    table = Table("procedure", "what it does", "devices", "--run")
    for r in rows:
        devices = " + ".join(d for d in ("stand", "probe") if r[d]) or "none"
        table.add_row(*map(cell, (r["name"], r["summary"], devices,
                                  "required" if r["needs_run"] else "")))
    console.print(table)
