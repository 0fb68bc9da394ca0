"""The runner: executes one procedure, records every step, and always leaves the station
safe.

A procedure is a plain function of a ``Context``. Inside it, each step is a ``with
ctx.step("name") as step:`` block; measurements are declared with their limits where they
are taken (``step.measure(...)``), as in OpenHTF. The runner owns the run record (plain
data, ``rig.records``), turns exceptions into the run's outcome, emits structured progress
events for the CLI and the daemon, and on any exit — pass, fail, error, Ctrl-C, SIGTERM —
stops the stand before the record is closed.
"""

from __future__ import annotations

import contextlib
import dataclasses
import getpass
import importlib.metadata
import platform
import socket
import threading
import traceback
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from calib.model import json_safe
from rig import __version__, reasons
from rig.clock import Clock
from rig.config import StationConfig
from rig.devices import Probe, ProbeError, ProbeIdentity, Stand
from rig.errors import Aborted, BadInput, DeviceError, RecordsError, RigError
from rig.interrupts import critical, interruptible
from rig.prompts import Prompt, Prompts, PromptTimeout
from rig.records import RUN_STATUSES as RUN_STATUSES  # re-exported: the records' statuses
from rig.records import (
    RecordStore,
    RunFiles,
    check_artifact_name,
    new_run_id,
    utc_now,
)
from rig.records.journal import Journal

# a run found interrupted (its process died) exits as an aborted one would have
EXIT_CODES = {"pass": 0, "fail": 1, "aborted": Aborted.exit_code, "interrupted": Aborted.exit_code}
_VERSIONED = ("numpy", "scipy", "pymodbus", "python-can", "canopen", "pyserial")


class RunBudgetExceeded(DeviceError):
    """The run took more stand time than its budget allows (a limping stand or probe)."""


@dataclass(frozen=True)
class Event:
    """A progress event: ``run_started``, ``step_started``, ``progress``, ``measurement``,
    ``step_ended``, ``message``, ``prompt`` (a question to the operator), ``prompt_ended``
    (its answer, or why there was none) or ``run_ended``; ``data`` is plain JSON-able data."""

    kind: str
    run_id: str
    time: str
    data: Mapping[str, Any]

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "run_id": self.run_id, "time": self.time, "data": self.data}


EventSink = Callable[[Event], None]


class Cancel(threading.Event):
    """A run's cancellation flag that also says who asked for the abort and why (a plain
    ``threading.Event`` works too: the abort is then the operator's, for the reason the
    run gives)."""

    def __init__(self) -> None:
        super().__init__()
        self.by: str | None = None
        self.account: str | None = None  # the account of who asked (rig.people)
        self.reason: str | None = None
        self.at: str | None = None

    def request(self, by: str | None, reason: str | None, account: str | None = None) -> None:
        """Ask the run to abort; the first request is the one recorded."""
        if not self.is_set():
            self.by, self.reason, self.at, self.account = by, reason, utc_now(), account
        self.set()


@dataclass(frozen=True)
class Limit:
    """An inclusive range; either end may be open."""

    low: float | None = None
    high: float | None = None

    @classmethod
    def within(cls, tolerance: float) -> Limit:
        return cls(-tolerance, tolerance)

    def passes(self, value: float) -> bool:
        return (self.low is None or value >= self.low) and (self.high is None or value <= self.high)


class Step:
    """One step of a run, as recorded in run.json."""

    def __init__(self, ctx: Context, name: str) -> None:
        self._ctx = ctx
        self.name = name
        self.record: dict[str, Any] = {
            "name": name,
            "status": "running",
            "started_at": utc_now(),
            "ended_at": None,
            "duration_s": None,
            "measurements": [],
            "data": {},
            "error": None,
        }
        self.failed = False

    def measure(
        self, name: str, value: float | None, unit: str, limit: Limit | None = None
    ) -> bool:
        """Record a measurement; with a limit, an out-of-limit value fails the step.
        A missing value (None) against a limit fails too: nothing passes unmeasured."""
        if limit is None:
            outcome = "info"
        else:
            outcome = "pass" if value is not None and limit.passes(value) else "fail"
        entry = {
            "name": name,
            "value": value,
            "unit": unit,
            "low": None if limit is None else limit.low,
            "high": None if limit is None else limit.high,
            "outcome": outcome,
        }
        self.record["measurements"].append(entry)
        self._ctx.emit("measurement", step=self.name, **entry)
        if outcome == "fail":
            self.failed = True
        return outcome != "fail"

    def fail(self, reason: str) -> None:
        """Fail the step for a reason that is not a single measurement."""
        self.failed = True
        self.record["data"].setdefault("failures", []).append(reason)


@dataclass(frozen=True)
class RunOptions:
    procedure: str
    expected_serial: str | None = None  # refuse any other probe
    method: str | None = None  # calibration method; None: the station config's
    parent_run: str | None = None  # artifacts come from this earlier run
    offline: bool = False  # verify: use saved validation captures instead of the stand
    repeat: int | None = None  # gauge: how many times the EOL is repeated
    requested_by: str | None = None  # who asked (the CLI user, an API client)
    operator_account: str | None = None  # their account (rig.people), when they have one
    customer: str | None = None  # whose probe it is (the certificate names them)

    def to_dict(self) -> dict[str, Any]:
        return {k: v for k, v in self.__dict__.items() if v not in (None, False)}


@dataclass
class Context:
    """What a procedure gets: the devices, the config, the run's files, the cancellation
    flag, and the results earlier steps left for later ones."""

    config: StationConfig
    clock: Clock
    files: RunFiles
    options: RunOptions
    cancel: threading.Event
    emit_event: EventSink
    prompts: Prompts = field(default_factory=Prompts)  # questions to the operator
    stand: Stand | None = None
    probe: Probe | None = None
    parent: Mapping[str, Any] | None = None  # the parent run's record, for reruns
    parent_dir: Path | None = None
    identity: ProbeIdentity | None = None
    results: dict[str, Any] = field(default_factory=dict)  # step name → what it produced
    timing_s: dict[str, float] = field(default_factory=dict)  # where the stand time went
    started_s: float = 0.0  # clock time the run began
    _steps: list[Step] = field(default_factory=list)
    _time_as: list[str] = field(default_factory=list)  # shares that take all stand time now

    @property
    def run_id(self) -> str:
        return self.files.run_id

    @property
    def serial(self) -> str | None:
        """The probe's serial: identified in this run, or known from the run it came from."""
        if self.identity is not None:
            return self.identity.serial
        return (self.files.record.get("probe") or {}).get("serial")

    def emit(self, kind: str, **data: Any) -> None:
        self.emit_event(Event(kind, self.run_id, utc_now(), json_safe(data)))

    def check_cancel(self) -> None:
        if self.cancel.is_set():
            reason = getattr(self.cancel, "reason", None)  # a Cancel says why (a signal …)
            raise Aborted(f"run aborted: {reason}" if reason else "run aborted by request")

    def check_budget(self) -> None:
        """End a run that has used more stand time than ``capture.run_budget_s`` allows
        (the thermal sleeve's soaks, ``chamber`` time, are not the stand's)."""
        budget = self.config.capture.run_budget_s
        used = self.clock.now() - self.started_s - self.timing_s.get("chamber", 0.0)
        if budget and used > budget:
            raise RunBudgetExceeded(
                f"the run has used {used:.0f} s of stand time, more than its budget of "
                f"{budget:g} s (capture.run_budget_s): the stand or the probe is too slow "
                "or too unreliable (see the retries of the capture)"
            )

    def count_move(self, requests: int) -> None:
        """One stand move and the Modbus requests it took, in the run's summary."""
        s = self.files.record["summary"]
        s["stand_moves"] = s.get("stand_moves", 0) + 1
        s["modbus_requests"] = s.get("modbus_requests", 0) + requests
        s["modbus_requests_per_move"] = round(s["modbus_requests"] / s["stand_moves"], 1)

    def ask(
        self,
        message: str,
        choices: Sequence[str] = ("OK",),
        *,
        key: str,
        pattern: str | None = None,
        placeholder: str | None = None,
        timeout_s: float | None = None,
    ) -> str:
        """Ask the operator and wait for the answer: one of ``choices`` (the first is the
        one that confirms), or with ``pattern`` (and no choices) a typed answer matching
        it. ``key`` names what is asked ("seat-probe"). Waits up to ``timeout_s`` (default
        ``[operator] prompt_timeout_s``), then aborts the run (``PromptTimeout``); an abort
        of the run ends the wait too. The question, who answered and what are recorded
        (``prompts`` in run.json) and emitted (``prompt``, ``prompt_ended``)."""
        self.check_cancel()
        timeout = self.config.operator.prompt_timeout_s if timeout_s is None else timeout_s
        prompt = Prompt(
            self.prompts.next_id(), key, message, tuple(choices) if pattern is None else (),
            pattern, placeholder, timeout or None,
        )
        step = self._steps[-1].name if self._steps and self._steps[-1].record[
            "status"] == "running" else None
        entry: dict[str, Any] = {**prompt.to_dict(), "step": step, "asked_at": utc_now()}
        self.files.record.setdefault("prompts", []).append(entry)
        try:
            answer, by, account = self.prompts.wait(
                prompt, self.cancel, lambda: self.emit("prompt", **entry)
            )
        except Aborted as exc:
            outcome = "timeout" if isinstance(exc, PromptTimeout) else "aborted"
            entry.update(outcome=outcome, answered_at=utc_now())
            self.emit("prompt_ended", id=prompt.id, key=key, outcome=outcome, answer=None, by=None)
            raise
        entry.update(outcome="answered", answer=answer, by=by, by_account=account,
                     answered_at=utc_now())
        self.emit("prompt_ended", id=prompt.id, key=key, outcome="answered", answer=answer, by=by)
        self.files.save()
        return answer

    def add_time(self, what: str, seconds: float) -> None:
        """Account stand time to the run and to the step in progress (inside ``time_as``,
        to its share)."""
        what = self._time_as[-1] if self._time_as else what
        self.timing_s[what] = self.timing_s.get(what, 0.0) + seconds
        if self._steps and self._steps[-1].record["status"] == "running":
            timing = self._steps[-1].record.setdefault("timing_s", {})
            timing[what] = round(timing.get(what, 0.0) + seconds, 3)

    @contextlib.contextmanager
    def time_as(self, what: str) -> Iterator[None]:
        """All the stand time inside is one share, ``what`` (the as-left check's moves and
        windows are not the tour's)."""
        started, before = self.clock.now(), self.timing_s.get(what, 0.0)
        self._time_as.append(what)
        try:
            yield
        finally:
            self._time_as.pop()
            inside = self.timing_s.get(what, 0.0) - before
            self.add_time(what, max(0.0, self.clock.now() - started - inside))

    def need_stand(self) -> Stand:
        if self.stand is None:
            raise BadInput(f"procedure {self.options.procedure} needs the stand, none is open")
        return self.stand

    def need_probe(self) -> Probe:
        if self.probe is None:
            raise BadInput(f"procedure {self.options.procedure} needs the probe, none is open")
        return self.probe

    def set_identity(self, identity: ProbeIdentity) -> None:
        self.identity = identity
        self.files.record["probe"] = {
            "serial": identity.serial,
            "firmware": identity.firmware,
            "device_name": identity.device_name,
        }
        self.files.bind_serial(identity.serial)
        self.files.save()

    def lineage(self) -> Iterator[tuple[Mapping[str, Any], Path]]:
        """This run's record, then the run it came from, and so on up the chain."""
        if self.files.dir is not None:
            yield self.files.record, self.files.dir
        store, run, run_dir = self.files.store, self.parent, self.parent_dir
        while run is not None and run_dir is not None:
            yield run, run_dir
            parent = run.get("parent_run")
            if parent is None:
                return
            run, run_dir = store.load(parent), store.find(parent)

    def artifact(self, name: str) -> Path:
        """An artifact of this run, or else of the run it came from (walking up the chain)."""
        check_artifact_name(name)
        for _, run_dir in self.lineage():
            if (run_dir / name).exists():
                return run_dir / name
        raise BadInput(
            f"{name} not found in run {self.run_id}"
            + (f" or the runs it came from ({self.options.parent_run} …)" if self.parent else "")
        )

    @contextlib.contextmanager
    def step(self, name: str) -> Iterator[Step]:
        self.check_cancel()
        step = Step(self, name)
        self._steps.append(step)
        self.files.record["steps"].append(step.record)
        started = self.clock.now()
        status: str = "error"
        leaving = True  # an exception is leaving the step
        try:
            self.files.save()  # so a record left by a killed run says which step it was in
            self.emit("step_started", step=name)
            yield step
            status = "fail" if step.failed else "pass"
            leaving = False
        except Aborted as exc:
            status = "aborted"
            step.record["error"] = {"type": "Aborted", "message": str(exc)}
            raise
        except KeyboardInterrupt as exc:
            status = "aborted"
            step.record["error"] = {"type": "Aborted", "message": _interrupt_text(exc)}
            raise
        except BaseException as exc:
            step.record["error"] = {"type": type(exc).__name__, "message": str(exc)}
            raise
        finally:
            step.record.update(
                status=status, ended_at=utc_now(), duration_s=round(self.clock.now() - started, 3)
            )
            step.record["data"] = json_safe(step.record["data"])
            with critical("saving the record"):
                try:
                    self.files.save()
                except RecordsError:
                    if not leaving:
                        raise
                    # the step's own exception ends the run; the runner's last save
                    # meets the full disk again and keeps the record in the journal
            self.emit("step_ended", step=name, status=status, error=step.record["error"])

    @property
    def failed(self) -> bool:
        return any(s.failed for s in self._steps)


Procedure = Callable[[Context], None]


@dataclass(frozen=True)
class RunResult:
    run_id: str
    status: Literal["pass", "fail", "error", "aborted"]
    exit_code: int
    record: Mapping[str, Any]
    run_dir: Path
    error: str | None


def software_versions() -> dict[str, str]:
    """What a record (and the central store's station row) says this station runs."""
    versions = {"rig": __version__, "python": platform.python_version()}
    for dist in _VERSIONED:
        with contextlib.suppress(importlib.metadata.PackageNotFoundError):
            versions[dist] = importlib.metadata.version(dist)
    return versions


def run(
    procedure: Procedure,
    options: RunOptions,
    config: StationConfig,
    clock: Clock,
    store: RecordStore,
    *,
    stand: Stand | None = None,
    probe: Probe | None = None,
    cancel: threading.Event | None = None,
    on_event: EventSink | None = None,
    finalize: Callable[[Context], None] | None = None,
    prompts: Prompts | None = None,
) -> RunResult:
    """Run ``procedure`` and record it. Never raises for what happens inside the run: the
    outcome is in the result (and on disk). ``finalize`` runs after the procedure, whatever
    happened (the report writer)."""
    # The record keeping is a critical section: an interrupt (a second Ctrl-C or
    # SIGTERM) cuts the procedure, never the writing of run.json and the index, and the
    # result is returned whatever comes meanwhile.
    with critical("recording the run", interrupt_after=False):
        return _run(procedure, options, config, clock, store, stand=stand, probe=probe,
                    cancel=cancel, on_event=on_event, finalize=finalize, prompts=prompts)


def _run(
    procedure: Procedure,
    options: RunOptions,
    config: StationConfig,
    clock: Clock,
    store: RecordStore,
    *,
    stand: Stand | None,
    probe: Probe | None,
    cancel: threading.Event | None,
    on_event: EventSink | None,
    finalize: Callable[[Context], None] | None,
    prompts: Prompts | None,
) -> RunResult:
    parent = parent_dir = None
    if options.parent_run is not None:
        parent_dir = store.find(options.parent_run)
        parent = store.load(options.parent_run)
    started_at = utc_now()
    # the station's count orders its runs whatever its clock says (rig.records.stats)
    sequence, clock_warning = store.next_sequence(started_at)
    record: dict[str, Any] = {
        "format": "rig-run/1",
        "run_id": new_run_id(),
        "sequence": sequence,
        "procedure": options.procedure,
        "parent_run": options.parent_run,
        "options": options.to_dict(),
        "status": "running",
        "started_at": started_at,
        "ended_at": None,
        "station": {
            "name": config.name, "config": config.source, "config_sha256": config.source_sha256,
        },
        "operator": options.requested_by or getpass.getuser(),
        "operator_account": options.operator_account,
        "customer": options.customer,
        # who issues its certificate and against what (ISO/IEC 17025 §7.8.2.1, §7.8.6)
        "laboratory": dataclasses.asdict(config.station.laboratory),
        "specification": config.quality.specification or None,
        "host": socket.gethostname(),
        "versions": software_versions(),
        "probe": dict(parent["probe"]) if parent and parent.get("probe") else None,
        "steps": [],
        "summary": {},
        "timing_s": {},
        "error": None,
    }
    if clock_warning is not None:
        record["warnings"] = [clock_warning]
    files = store.new_run(record)
    ctx = Context(
        config=config,
        clock=clock,
        files=files,
        options=options,
        cancel=cancel or threading.Event(),
        emit_event=on_event or (lambda event: None),
        prompts=prompts or Prompts(),
        stand=stand,
        probe=probe,
        parent=parent,
        parent_dir=parent_dir,
    )
    if record["probe"]:
        files.bind_serial(record["probe"]["serial"])
    started = ctx.started_s = clock.now()
    ctx.emit("run_started", procedure=options.procedure, parent_run=options.parent_run)
    status: str
    error: BaseException | None = None
    try:
        with interruptible():
            procedure(ctx)
        if not ctx.failed:  # an abort asked while the last step ran (the write) ends it so
            ctx.check_cancel()
        status = "fail" if ctx.failed else "pass"
    except (Aborted, KeyboardInterrupt) as exc:
        status, error = "aborted", exc
    except RigError as exc:
        status, error = "error", exc
    except Exception as exc:  # a bug: recorded with its traceback, never swallowed silently
        status, error = "error", exc
        record["traceback"] = traceback.format_exc()
    finally:
        _make_safe(ctx)
    if error is not None:
        if isinstance(error, KeyboardInterrupt):
            message = _interrupt_text(error)
        else:
            message = str(error) or type(error).__name__
        record["error"] = {
            "type": type(error).__name__, "message": message,
            "exit_code": _exit_code(status, error), **_cause(error),
        }
    if status == "aborted":
        record["abort"] = _abort(ctx.cancel, record, record["error"]["message"])
    record.update(status=status, ended_at=utc_now())
    if status == "pass" and options.procedure == "eol" and config.quality.require_release:
        hold(record)
    _close_summary(record)
    cycle_s = clock.now() - started
    record["summary"]["cycle_time_s"] = round(cycle_s, 3)
    if ctx.timing_s:  # the rest: requests, streams starting, identity, write-back
        ctx.timing_s["host"] = max(0.0, cycle_s - sum(ctx.timing_s.values()))
    record["timing_s"] = {k: round(v, 3) for k, v in ctx.timing_s.items()}
    serial = ctx.identity.serial if ctx.identity else (record.get("probe") or {}).get("serial")
    try:
        files.bind_serial(serial)
        if finalize is not None:
            try:
                finalize(ctx)
            except Exception as exc:  # the record must still be saved
                record.setdefault("warnings", []).append(f"report not written: {exc}")
        record["summary"] = json_safe(record["summary"])
        files.save()
    except RecordsError as exc:
        status, error = "error", exc
        _unsaved(ctx, exc)
    ctx.emit("run_ended", status=status, summary=record["summary"], error=record["error"])
    return RunResult(
        record["run_id"], status, _exit_code(status, error), record,  # type: ignore[arg-type]
        files.intended_dir(serial), record["error"]["message"] if record["error"] else None,
    )


def _close_summary(record: dict[str, Any]) -> None:
    """The closed run's reason and what its probe holds now (``rig.reasons``)."""
    record["summary"]["reason"] = reasons.reason(record)
    record["summary"]["probe_calibration"] = reasons.probe_state(record)


def _unsaved(ctx: Context, exc: RecordsError) -> None:
    """The run's last save failed (a full disk): it ends as an error of the station, its
    outcome kept in the journal for the next start to write as its record (and printed)."""
    record = ctx.files.record
    outcome = record["status"]
    kept = Journal(ctx.files.store.root)
    before = record.get("error") or {}
    record["summary"]["outcome_before_save_failed"] = outcome
    record["status"] = "error"
    message = f"the run's record could not be saved ({exc})"
    if before.get("type") != "RecordsError":
        message += f"; it ended {outcome}" + (f" ({before['message']})" if before else "")
    record["error"] = {"type": "RecordsError", "message": message, "exit_code": exc.exit_code}
    _close_summary(record)
    if kept.keep(json_safe(record)):
        record["error"]["message"] += (
            f"; its record is kept in {kept.path} until the next start writes it"
        )
    else:
        record["error"]["message"] += "; it could not be kept on disk: this is its only account"
    record["summary"]["reason"] = record["error"]["message"]


def _interrupt_text(exc: KeyboardInterrupt) -> str:
    # a signal the CLI handles names itself (rig.interrupts); a bare one is a Ctrl-C
    return str(exc) or "interrupted (Ctrl-C)"


def _cause(error: BaseException) -> dict[str, Any]:
    """What the operator's instruction follows (rig.reasons.instruction): which device
    failed, and a stand's alarms (axis, code, meaning) when it is in alarm."""
    from rig.stand.errors import StandError

    cause: dict[str, Any] = {}
    if isinstance(error, StandError):
        cause["device"] = "stand"
    elif isinstance(error, ProbeError):
        cause["device"] = "probe"
    alarms = getattr(error, "alarms", None)
    if isinstance(alarms, tuple) and alarms:
        cause["alarms"] = [{"axis": a.axis, "code": a.code, "meaning": a.meaning} for a in alarms]
    return cause


def _abort(cancel: threading.Event, record: Mapping[str, Any], message: str) -> dict[str, Any]:
    """Who aborted the run and why: the request's (``Cancel``), else the operator's (a
    Ctrl-C) or nobody's (no answer in time)."""
    by = getattr(cancel, "by", None)
    if by is None and cancel.is_set():
        by = record.get("operator")
    account = getattr(cancel, "account", None)
    if account is None and by is not None and by == record.get("operator"):
        account = record.get("operator_account")
    return {"by": by, "by_account": account, "reason": getattr(cancel, "reason", None) or message,
            "at": getattr(cancel, "at", None) or utc_now()}


def hold(record: dict[str, Any]) -> None:
    """A passed EOL's certificate awaits release by a second person (``[quality]
    require_release``): the audit trail starts with the hold."""
    record["release"] = {
        "state": "awaiting", "trail": [
            {"action": "held", "by": "rig", "at": utc_now(),
             "reason": "[quality] require_release: released by a second, named person"}],
    }
    record["summary"]["release"] = "awaiting"


def _exit_code(status: str, error: BaseException | None) -> int:
    if status in EXIT_CODES:
        return EXIT_CODES[status]
    return error.exit_code if isinstance(error, RigError) else 3


def _make_safe(ctx: Context) -> None:
    """Stop the stand whatever happened; a failure to stop is recorded, not raised."""
    if ctx.stand is None:
        return
    try:
        ctx.stand.stop()
    except Exception as exc:
        ctx.files.record.setdefault("warnings", []).append(f"stand stop failed: {exc}")
