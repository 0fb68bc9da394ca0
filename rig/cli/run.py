"""``rig eol``, ``rig run PROCEDURE`` and ``rig procedures``: run the station's procedures
with a live progress display, Ctrl-C / SIGTERM as a safe abort, and the outcome as the exit
code (0 pass, 1 fail, 2 bad input or config, 3 device error, 4 aborted)."""

from __future__ import annotations

import contextlib
import dataclasses
import getpass
import signal
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, TextIO

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

import procedures
from calib.fit import METHODS
from rig import config as station_config
from rig import reasons
from rig.cli.common import (
    JSON_OPTION,
    STATION_OPTION,
    STATUS_STYLES,
    cell,
    console,
    err_console,
    exits_on_error,
    print_error,
    print_json,
    say,
    text,
)
from rig.config import StationConfig
from rig.devices import validate_serial
from rig.errors import Aborted, BadInput, RigError
from rig.interrupts import critical, interrupt
from rig.prompts import Prompts
from rig.records import validate_run_id
from rig.records.outbox import spawn_background_sync
from rig.runner import Cancel, Event, RunOptions, RunResult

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
METHOD_OPTION = typer.Option(
    None, "--method", help="Calibration method: two-stage or paper (default: the station config)."
)


@contextlib.contextmanager
def cancel_on_signals() -> Iterator[Cancel]:
    """Ctrl-C and SIGTERM ask the run to abort safely (the stand is stopped, the run
    recorded); a second one interrupts at once — except the EEPROM write and the record
    keeping, which finish first (``rig.interrupts``)."""
    cancel = Cancel()

    def handler(signum: int, frame: Any) -> None:
        name = signal.Signals(signum).name
        if cancel.is_set():
            finishing = interrupt(name)  # raises KeyboardInterrupt unless it must wait
            say("[yellow]{}: {} first…[/]", name, finishing, err=True)
            return
        # Ctrl-C is the operator's at the terminal; SIGTERM comes from the system
        cancel.request(None if signum == signal.SIGINT else "system",
                       f"{'Ctrl-C' if signum == signal.SIGINT else name} at the station")
        say("[yellow]{}: aborting the run safely…[/]", name, err=True)

    previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield cancel
    finally:
        for s, h in previous.items():
            signal.signal(s, h)



class ProgressView:
    """Shows the runner's events as they come: a line when a step starts, its messages,
    a bar while a pose set is captured (pose k of n, time left) that is cleared when the
    capture ends, and a line when a step does not pass. Everything from the run (pose
    ids, messages) is printed as plain text, never read as markup."""

    def __init__(self, console: Console = err_console) -> None:
        self.progress = Progress(
            TextColumn("{task.description}", markup=False), BarColumn(), MofNCompleteColumn(),
            TextColumn("{task.fields[pose]}", markup=False), TimeRemainingColumn(),
            console=console, transient=True,
        )
        self.tasks: dict[str, Any] = {}
        self.live = False  # the bars are on screen (only on a terminal)

    def pause(self) -> None:
        if self.live:
            self.progress.stop()

    def resume(self) -> None:
        if self.live:
            self.progress.start()

    def say(self, template: str, *values: object) -> None:
        self.progress.console.print(text(template, *values), highlight=False, soft_wrap=True)

    def __call__(self, event: Event) -> None:
        data = event.data
        if event.kind == "progress":
            task = self.tasks.get(data["step"])
            if task is None:
                task = self.tasks[data["step"]] = self.progress.add_task(
                    f"  {data['step']}", total=data["n"], pose=""
                )
            self.progress.update(task, completed=data["k"], pose=str(data["pose"]))
        elif event.kind == "step_started":
            self.say("[bold]▶ {}[/]", data["step"])
        elif event.kind == "step_ended":
            task = self.tasks.pop(data["step"], None)
            if task is not None:
                self.progress.remove_task(task)
            if data["status"] != "pass":
                message = (data.get("error") or {}).get("message") or ""
                colour = STATUS_STYLES.get(data["status"], "default")
                self.say(f"[{colour}]  {{}}: {{}}[/]{{}}", data["step"], data["status"],
                         f" — {message}" if message else "")
        elif event.kind == "message":
            self.say("  {}", data["text"])
        elif event.kind == "prompt_ended":
            if data["outcome"] == "answered":
                self.say("  answered {} ({})", data["answer"], data["by"])
            else:
                self.say("[yellow]  no answer: {}[/]", data["outcome"])


class TerminalAnswers:
    """Answers the operator prompts at the terminal: shows the question (the live bars
    paused), reads the answer from standard input — a choice by its name, its number or
    the start of its name, or typed text; ``abort`` aborts the run — and hands it to the
    run. One reader thread for the whole command, started at the first question."""

    def __init__(
        self, prompts: Prompts, cancel: threading.Event, view: ProgressView | None,
        stdin: TextIO | None = None, answered_by: str | None = None,
        operator: str = "terminal",
    ) -> None:
        self.prompts, self.cancel, self.view = prompts, cancel, view
        self.stdin = stdin
        self.answered_by = answered_by  # someone else answers (the simulated operator)
        self.operator = operator  # who answers at this terminal, for the record
        self._reader: threading.Thread | None = None
        self._closed = threading.Event()  # standard input is at its end

    def __call__(self, event: Event) -> None:
        if event.kind == "prompt":
            self._show(event.data)
        elif event.kind == "prompt_ended" and self.view is not None:
            self.view.resume()
        if self.view is not None:
            self.view(event)

    def _show(self, data: Any) -> None:
        if self.view is not None:
            self.view.pause()
        choices = data.get("choices") or []
        offer = (
            ", ".join(f"{i}) {c}" for i, c in enumerate(choices, start=1))
            if choices else f"type it ({data.get('placeholder') or 'text'})"
        )
        say("[bold cyan]?[/] [bold]{}[/]", data["message"], err=True, soft_wrap=True)
        if self.answered_by is not None:
            say("  answered by the {}", self.answered_by, err=True, soft_wrap=True)
            return
        say("  {}; abort: abort the run", offer, err=True, soft_wrap=True)
        if self._closed.is_set():
            self._nobody()
        if self._reader is None:
            self._reader = threading.Thread(target=self._read, name="prompt answers",
                                            daemon=True)
            self._reader.start()

    def _read(self) -> None:
        while True:
            line = (self.stdin or sys.stdin).readline()
            if line == "":
                self._closed.set()
                if self.prompts.pending() is not None:
                    self._nobody()
                return
            prompt = self.prompts.pending()
            if prompt is None:
                continue
            typed = line.strip()
            if typed.lower() == "abort":
                _request(self.cancel, self.operator, "aborted at the terminal")
                continue
            try:
                self.prompts.answer(prompt.id, _choice(typed, prompt.choices), self.operator)
            except BadInput as exc:
                print_error(str(exc))

    def _nobody(self) -> None:
        print_error("standard input is closed: nobody can answer; aborting the run")
        _request(self.cancel, "nobody", "standard input closed: nobody could answer")


def _request(cancel: threading.Event, by: str | None, reason: str) -> None:
    """Abort the run, saying who and why when the flag can hold it (``Cancel``)."""
    if isinstance(cancel, Cancel):
        cancel.request(by, reason)
    else:
        cancel.set()


def _choice(text: str, choices: Sequence[str]) -> str:
    """What the operator typed as one of the choices: its number, its name or the start of
    it (when only one choice starts so); anything else is passed on to be refused."""
    if not choices:
        return text
    if text.isdigit() and 1 <= int(text) <= len(choices):
        return choices[int(text) - 1]
    starting = [c for c in choices if c.lower().startswith(text.lower())] if text else []
    return starting[0] if len(starting) == 1 else text


def _operator(config: StationConfig, name: str | None, customer: str | None = None
              ) -> dict[str, str | None]:
    """Who runs it (``--operator``, else the login name) — the account with its name when
    it names one of the station's (rig.people) — and for whom (``--customer``)."""
    from rig.people import account_store
    from rig.records.release import check_name

    who = getpass.getuser() if name is None else check_name(name, "--operator")
    account = account_store(config).find(who)  # no accounts file: none
    return {"requested_by": account.name if account else who,
            "operator_account": account.id if account else None,
            "customer": None if customer is None else check_name(customer, "--customer")}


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


@contextlib.contextmanager
def _refusals(procedure: str, as_json: bool) -> Iterator[None]:
    """A request refused before any run began (a bad config or option, a busy station),
    or interrupted then: the error and its exit code — with --json, also one answer."""
    try:
        yield
    except RigError as exc:
        if as_json:
            print_json(_refusal_json(procedure, exc))
            raise typer.Exit(exc.exit_code) from None
        with exits_on_error():
            raise
    except KeyboardInterrupt:
        error = Aborted("interrupted before the run began: nothing was done")
        if as_json:
            print_json(_refusal_json(procedure, error) | {"verdict": "aborted"})
        else:
            print_error(error)
        raise typer.Exit(error.exit_code) from None


def _launch(
    options: RunOptions, config: StationConfig, sim: bool, as_json: bool, station: Path | None,
    cancel: threading.Event, unattended: bool = False,
) -> None:
    """Run ``options`` and print the outcome; ``unattended`` (a simulated bench only): the
    simulated operator answers the prompts (and its hands do what they ask)."""
    started = time.monotonic()
    view = None if as_json else ProgressView()
    prompts = Prompts()
    if unattended:
        from rig.sim.operator import SimOperator

        SimOperator(prompts)
    answers = TerminalAnswers(prompts, cancel, view,
                              answered_by="simulated operator" if unattended else None,
                              operator=options.requested_by or "terminal")
    live = view is not None and err_console.is_terminal
    progress = view.progress if live else contextlib.nullcontext()  # type: ignore[union-attr]
    # From here to the printed outcome an interrupt cuts only what may be cut (opening the
    # devices, the procedure itself); the records, the teardown and the outcome finish.
    with (
        _refusals(options.procedure, as_json),
        critical("recording the run", interrupt_after=False),
    ):
        with progress:
            if view is not None:
                view.live = live
            result = procedures.execute(
                options, config, sim=sim, cancel=cancel, on_event=answers,
                prompts=prompts, on_note=_print_note,
            )
        wall_s = time.monotonic() - started
        if as_json:
            print_json(_result_json(result, wall_s))
        else:
            _print_result(result, config, wall_s)
    # the central store gets the run from a process of its own; this one exits at once
    spawn_background_sync(config, station)
    raise typer.Exit(result.exit_code)


def _print_note(line: str) -> None:
    """What reconciling the records found (on stderr, so --json output stays one object)."""
    say("[yellow]records: {}[/]", line, err=True, soft_wrap=True)


def _refusal_json(procedure: str, error: RigError) -> dict[str, Any]:
    """The --json answer when no run began (no run id, nothing written)."""
    return {
        "run_id": None, "procedure": procedure, "serial": None, "verdict": "error",
        "exit_code": error.exit_code, "error": str(error), "reason": str(error),
        "coefficients_written": False,
    }


def _result_json(result: RunResult, wall_s: float) -> dict[str, Any]:
    summary = result.record.get("summary") or {}
    return {
        "run_id": result.run_id,
        "procedure": result.record["procedure"],
        "serial": (result.record.get("probe") or {}).get("serial"),
        "verdict": result.status,
        "exit_code": result.exit_code,
        "error": result.error,
        "reason": summary.get("reason"),
        "instruction": reasons.instruction(result.record),
        "max_inc_err_deg": summary.get("max_inc_err_deg"),
        "max_tf_err_deg": summary.get("max_tf_err_deg"),
        "max_az_err_deg": summary.get("max_az_err_deg"),
        "cycle_time_s": summary.get("cycle_time_s"),
        "kinematic_bound_s": summary.get("kinematic_bound_s"),
        "modbus_requests_per_move": summary.get("modbus_requests_per_move"),
        "wall_time_s": round(wall_s, 2),
        "timing_s": result.record.get("timing_s"),
        "coefficients_written": summary.get("coefficients_written", False),
        "probe_calibration": reasons.probe_state(result.record),
        "qualification": result.record.get("qualification")
        or summary.get("qualification"),
        "coefficients_crc": summary.get("coefficients_crc"),
        "parent_run": result.record.get("parent_run"),
        "run_dir": str(result.run_dir),
        # null when it could not be written (a full disk): drawn at the next start
        "report": str(result.run_dir / "report.html") if result.record.get("report") else None,
        "certificate": str(result.run_dir / "certificate.pdf")
        if result.record.get("certificate") else None,
        "operator": result.record.get("operator"),
        "release": summary.get("release"),
        "warnings": list(result.record.get("warnings") or []),
        **_check_json(summary),
    }


def _check_json(summary: dict[str, Any]) -> dict[str, Any]:
    """A check's findings (procedures.check): its cause, action, measurements, the seat's
    field now and the runs it put under review."""
    found = summary.get("check")
    if not isinstance(found, dict):
        return {}
    return {k: found.get(k) for k in ("cause", "action", "seat_field_nt",
                                      "seat_field_vector_nt", "suspects", "measurements")}


def _print_result(result: RunResult, config: StationConfig, wall_s: float) -> None:
    doc = _result_json(result, wall_s)
    colour = STATUS_STYLES.get(result.status, "yellow")
    say(
        f"[bold {colour}]{{}}[/]  {{}}  probe {{}}  run {{}}",
        result.status.upper(), doc["procedure"], doc["serial"] or "unidentified", result.run_id,
    )
    if doc["reason"]:
        say(f"[{colour}]{{}}[/]", doc["reason"], soft_wrap=True)
    if doc["instruction"]:
        say("{}", doc["instruction"], soft_wrap=True)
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
    if result.record["procedure"] in ("qualify", "gauge", "check"):
        _print_measurements(result.record)
    if doc["timing_s"]:  # stand time: none for a procedure without devices
        where = ", ".join(f"{k} {v:.1f} s" for k, v in doc["timing_s"].items())
        say("cycle time {} s ({}); wall {} s", f"{doc['cycle_time_s']:.1f}", where,
            f"{wall_s:.1f}", soft_wrap=True)
    else:
        say("wall time {} s", f"{wall_s:.1f}")
    if result.record["procedure"] in ("eol", "write"):
        say("coefficients {}", _probe_words(doc))
    if (result.run_dir / "coefficients.json").exists() and result.record["procedure"] == "fit":
        say("coefficients {}", result.run_dir / "coefficients.json", soft_wrap=True)
    say("record {}", result.run_dir, soft_wrap=True)
    if doc["report"] is not None:
        say("report {}", doc["report"], soft_wrap=True)
    else:
        why = next((w for w in doc["warnings"] if w.startswith("report not written")),
                   "report not written")
        say("[yellow]no report: {}; it is drawn at the next start[/]", why, soft_wrap=True)
    if doc["certificate"]:
        say("certificate {}", doc["certificate"], soft_wrap=True)
    if doc["release"] == "awaiting":
        say("[yellow]the certificate awaits release[/]: rig runs release {} --by ACCOUNT "
            "--reason … (a quality account other than the performer's signs it)",
            result.run_id, soft_wrap=True)


def _probe_words(doc: dict[str, Any]) -> str:
    """What the probe's EEPROM holds after the run, in words (``reasons.probe_state``)."""
    state = doc["probe_calibration"]
    if state == "written":
        crc = doc["coefficients_crc"]
        return "written" + (f", CRC 0x{crc:08X}" if isinstance(crc, int) else "")
    if state == "restored":
        return "NOT written: the failed write was rolled back to the previous calibration"
    if state == "unknown":
        return "UNKNOWN: the write did not end cleanly; check the probe (rig run identify)"
    return "NOT written: the probe keeps its previous calibration"


def _print_measurements(record: dict[str, Any]) -> None:
    """The last step's measurements, against their limits (a qualification, a gauge study)."""
    steps = record.get("steps") or []
    if not steps:
        return
    table = Table("", "value", "limit", "", show_header=True, box=None)
    for m in steps[-1].get("measurements") or []:
        unit = reasons.unit_of(m)
        ok = m.get("outcome")
        colour = {"pass": "green", "fail": "red"}.get(ok, "default")
        table.add_row(
            cell(reasons.words(m["name"])),
            text(f"[{colour}]{{}}[/]", reasons.number(m.get("value"), unit, 4)),
            cell(reasons.limit_text(m.get("low"), m.get("high"), unit)),
            cell("" if ok == "info" else ok),
        )
    if table.row_count:
        console.print(table)


def eol(
    sim: bool = SIM_OPTION,
    station: Path = STATION_OPTION,
    serial: str = SERIAL_OPTION,
    probe: str = PROBE_OPTION,
    method: str = METHOD_OPTION,
    operator: str = OPERATOR_OPTION,
    customer: str = CUSTOMER_OPTION,
    as_json: bool = JSON_OPTION,
) -> None:
    """The whole end-of-line calibration of the probe in the fixture:
    identify → capture → fit → verify → write, recorded with a report."""
    with cancel_on_signals() as cancel:  # from the start: an attempt is always answered
        with _refusals("eol", as_json):
            config = _with_probe_interface(station_config.load(station), probe)
            expected = None if serial is None else validate_serial(serial, "--serial")
            options = RunOptions(
                "eol", expected_serial=expected, method=_check_method(method),
                **_operator(config, operator, customer),
            )
        _launch(options, config, sim, as_json, station, cancel)


def thermal(
    sim: bool = SIM_OPTION,
    station: Path = STATION_OPTION,
    serial: str = SERIAL_OPTION,
    probe: str = PROBE_OPTION,
    time_scale: float = typer.Option(
        None, "--time-scale", min=0, max=1000,
        help="With --sim: clock seconds per wall second at most (default 0: unpaced; the "
        "chamber takes hours of clock time).",
    ),
    method: str = typer.Option(
        None, "--method", help="plateaus (soak at each temperature and tour there) or "
        "sweep (tour again and again while the sleeve ramps over the range); default "
        "[thermal] method.",
    ),
    operator: str = OPERATOR_OPTION,
    customer: str = CUSTOMER_OPTION,
    as_json: bool = JSON_OPTION,
) -> None:
    """Temperature calibration of the probe in the thermal sleeve: tours along one sweep
    over the range of [thermal] (or, --method plateaus, a tour at each temperature), the
    coefficients as polynomials in temperature, verified at each validation temperature,
    written as a layout-2 block; the sleeve is left off."""
    with cancel_on_signals() as cancel:
        with _refusals("thermal", as_json):
            config = _with_probe_interface(station_config.load(station), probe)
            expected = None if serial is None else validate_serial(serial, "--serial")
            if sim:
                config = dataclasses.replace(config, sim=dataclasses.replace(
                    config.sim, time_scale=time_scale or 0.0
                ))
            if method is not None:
                if method not in ("plateaus", "sweep"):
                    raise BadInput(f"--method: expected plateaus or sweep, got {method!r}")
                config = dataclasses.replace(config, thermal=dataclasses.replace(
                    config.thermal, method=method
                ))
            options = RunOptions("thermal", expected_serial=expected,
                                 **_operator(config, operator, customer))
        _launch(options, config, sim, as_json, station, cancel)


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
    with cancel_on_signals() as cancel:  # from the start: an attempt is always answered
        with _refusals(procedure, as_json):
            config = _with_probe_interface(station_config.load(station), probe)
            procedures.get(procedure)
            options = RunOptions(
                procedure,
                expected_serial=None if serial is None else validate_serial(serial, "--serial"),
                method=_check_method(method),
                parent_run=None if run_id is None else validate_run_id(run_id),
                offline=offline,
                **_operator(config, operator),
            )
        _launch(options, config, sim, as_json, station, cancel)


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
