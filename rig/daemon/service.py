"""The station service that `rig serve` runs: it owns the station for its whole life (the
station lock, the simulated bench with ``--sim``, the devices), watches the fixture for
probes, and runs one procedure at a time — through ``procedures.execute``, exactly as
`rig eol` and `rig run` do, with the daemon's open devices.

Threads: the probe watcher polls the fixture while the station is idle; each run has its
own thread; the HTTP server's threads call ``start``, ``abort`` and ``status``. State that
they share is guarded by one lock and published to ``hub`` (the SSE fan-out) as it
changes. The state shown to people is derived from the facts (``_state``), never stored
beside them, so the two cannot disagree.

Auto start: with ``auto_start``, a probe newly seen in the fixture starts the EOL with
``expected_serial`` set to the serial seen. Any run on a probe marks that insertion as
handled: the next auto start needs the probe removed, or a different serial in the
fixture, so a probe is never calibrated twice by accident. A probe already in the
fixture when the daemon starts counts as handled too (it may be the one calibrated just
before a restart): start it by hand, or insert it again.

Started by hand, the same holds: a procedure that writes to the probe (``WRITING``) is
refused on a probe whose last run in this insertion reached a verdict (pass or fail)
unless the request says ``again`` — the operator page asks the operator first. After an
error or an abort it may start again at once (that is what the instruction says).
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import procedures
from calib.quantities import ANGLES
from rig import __version__, drivers, reasons
from rig.config import StationConfig
from rig.daemon.devices import Devices
from rig.daemon.errors import (
    Busy,
    DaemonError,
    NotFound,
    NotReady,
    Unauthorized,
    Unavailable,
)
from rig.daemon.events import EventHub
from rig.daemon.fixture import Fixture, Seen
from rig.daemon.metrics import StationMetrics
from rig.daemon.people import StationPeople
from rig.daemon.records_watch import RecordsWatch
from rig.devices import Probe, ProbeTimeout
from rig.errors import DeviceError, RigError, quoted
from rig.people import SignInRefused
from rig.prompts import Prompts
from rig.records import Interrupted, RecordStore, check_probe, stats, utc_now
from rig.records.checks import check_state, note_event
from rig.records.qualification import station_state
from rig.records.reconcile import close_unended
from rig.records.record import NUMERIC_SUMMARY
from rig.records.seat_watch import seat_shift, warning
from rig.runner import Cancel, Event, RunOptions, RunResult
from rig.sim.bench import SimBench
from rig.station import station_lock

if TYPE_CHECKING:
    from rig.daemon.gate import AcceptGate
    from rig.records.sync import BackgroundSync

log = logging.getLogger("rig.daemon")

AUTO_START_BY = "rig serve (auto start)"
START_TIMEOUT_S = 60.0  # wall: for the devices to be free and the run's first event
SHUTDOWN_WAIT_S = 30.0  # wall: for an aborted run to stop the stand and be recorded
# wall, closing after a run that did not end at its abort: how long the devices it holds
# are waited for, and then the run once more before it is recorded as interrupted
DEVICES_WAIT_S = 10.0
UNENDED_WAIT_S = 5.0
WRITING = ("eol", "write", "thermal")  # procedures that change the probe's calibration
VERDICTS = ("pass", "fail")  # a run that judged the unit
STATES = (
    "starting", "waiting-for-probe", "ready", "running", "aborting", "finished",
    "device-error", "stopping",
)  # fmt: skip


@dataclass
class ActiveRun:
    options: RunOptions
    needs_stand: bool
    needs_probe: bool
    cancel: Cancel = field(default_factory=Cancel)
    started: threading.Event = field(default_factory=threading.Event)  # run id known, or failed
    run_id: str | None = None
    started_at: str | None = None
    step: str | None = None
    progress: dict[str, Any] | None = None
    message: str | None = None
    prompt: dict[str, Any] | None = None  # the question waiting for the operator
    prompt_deadline: float | None = None  # time.monotonic() when it times out (None: never)
    prompts: Prompts = field(default_factory=Prompts)
    start_error: BaseException | None = None
    thread: threading.Thread | None = None

    def _prompt(self) -> dict[str, Any] | None:
        """The waiting question, with the seconds left to answer it (``left_s``)."""
        if self.prompt is None or self.prompt_deadline is None:
            return self.prompt
        left_s = max(0.0, self.prompt_deadline - time.monotonic())
        return {**self.prompt, "left_s": round(left_s, 1)}

    def to_dict(self) -> dict[str, Any]:
        return {
            "run_id": self.run_id,
            "procedure": self.options.procedure,
            "options": self.options.to_dict(),
            "started_at": self.started_at,
            "step": self.step,
            "progress": self.progress,
            "message": self.message,
            "prompt": self._prompt(),
            "steps": list(procedures.get(self.options.procedure).step_names(self.options)),
            "aborting": self.cancel.is_set(),
        }


def devices_line(devices: Mapping[str, Mapping[str, Any]]) -> str:
    """The devices in a line a person reads: "stand at modbus-tcp …: ok (firmware 2.3);
    probe at probe-can …: not available (no heartbeat)"."""
    parts = []
    for name, d in devices.items():
        if d.get("ok"):
            state = "ok" + (f" (firmware {d['firmware']})" if d.get("firmware") else "")
        else:
            state = f"not available ({d.get('error') or 'not opened yet'})"
        parts.append(f"{name} at {d.get('endpoint')}: {state}")
    return "; ".join(parts)


def _prompt_line(kind: str, data: Mapping[str, Any]) -> str:
    if kind == "prompt":
        return f"asks the operator: {data.get('message')}"
    if data.get("outcome") == "answered":
        return f"answered {data.get('answer')!r} ({data.get('by')})"
    return f"prompt ended without an answer ({data.get('outcome')})"


def result_summary(result: RunResult) -> dict[str, Any]:
    record, summary = result.record, result.record.get("summary") or {}
    return {
        "run_id": result.run_id,
        "procedure": record.get("procedure"),
        "status": result.status,
        "serial": (record.get("probe") or {}).get("serial"),
        "reason": summary.get("reason"),
        "instruction": reasons.instruction(record),
        "next": reasons.next_step(record),
        "started_at": record.get("started_at"),
        "ended_at": record.get("ended_at"),
        **{
            k: summary.get(k)
            for k in (
                *NUMERIC_SUMMARY, "coefficients_written", "coefficients_crc", "release",
            )
        },
        # null while it is owed (it could not be written: drawn when there is room)
        "report": f"/api/runs/{result.run_id}/report" if record.get("report") else None,
    }


class StationService:
    def __init__(
        self,
        config: StationConfig,
        *,
        sim: bool = False,
        token: str | None = None,
        auto_start: bool | None = None,
        hub: EventHub | None = None,
    ) -> None:
        self.config = config
        self.sim = sim
        self.token = token
        self.auto_start = config.daemon.auto_start if auto_start is None else auto_start
        self.hub = hub or EventHub(max_subscribers=config.daemon.max_event_clients)
        self.store = RecordStore.of(config)  # with a central store, saves queue runs
        self.metrics = StationMetrics(self)
        self.records = RecordsWatch(self.store, config.records.min_free_mb,
                                    config.records.min_free_inodes)
        self.gate: AcceptGate | None = None  # rig serve's connections (rig.daemon.gate)
        self.sync: BackgroundSync | None = None
        self.bench: SimBench | None = None
        self.devices: Devices | None = None
        self.started_at = utc_now()
        self._lock = threading.RLock()
        self._stack = contextlib.ExitStack()
        self._fixture = Fixture()
        self._active: ActiveRun | None = None
        self._last: dict[str, Any] | None = None
        self._seat = seat_shift(config, self.store)  # the seat's watch, again after each run
        self._looked = False  # the watcher has seen the fixture once
        self._started = self._stopping = self._closed = False
        self._wake = threading.Event()  # the watcher looks again at once
        self._watcher: threading.Thread | None = None
        self._looking: Probe | None = None  # the probe the watcher's presence look waits on
        self._look_lock = threading.Lock()
        self._interrupted: list[Interrupted] = []  # their probe not looked at yet
        self.people = StationPeople(config, self._publish_status)  # accounts, sign-ins
        self.accounts, self.sessions = self.people.accounts, self.people.sessions
        self._catching_up = False  # the records are being brought up to date: no run

    # ------------------------------------------------------------ life

    def start(self) -> StationService:
        """Take the station lock (refused, naming the holder, if another `rig serve` or
        `rig eol` has it), start the simulated bench with an empty fixture (``sim``), open
        the devices (one that is down is reported and retried), start the watcher."""
        with self._lock:
            if self._started:
                return self
            self._started = True
        try:
            self._stack.enter_context(station_lock(self.config, "rig serve", devices=not self.sim))
            self._stack.callback(self._record_unended_run)  # the last thing under the lock
            self._interrupted, notes = self.records.reconcile()
            for line in notes:
                log.warning("records: %s", line)
            self.records.look()
            if self.config.records.central:
                from rig.records.sync import BackgroundSync  # psycopg only when it is used

                self.sync = BackgroundSync(self.config).start()
                self._stack.callback(self.sync.close)
            if self.sim:
                self.bench = self._stack.enter_context(SimBench(self.config))
                self.bench.probe.remove()  # on the line, probes are put in after start-up
            devices = Devices(self.config, self.bench, on_error=self.metrics.device_failed,
                              on_event=lambda kind, what: note_event(self.config, kind, what))
            self._stack.callback(self._close_devices, devices)
            with devices.lock:
                devices.open_missing(force=True)
            self.devices = devices
            self._watcher = threading.Thread(
                target=self._watch, name="rig serve: probe watcher", daemon=True
            )
            self._watcher.start()
        except BaseException:
            self._stack.close()
            raise
        log.info("station %s: %s", self.config.name, devices_line(devices.status()))
        note_event(self.config, "start", f"rig serve {__version__}")  # a check is due first
        self._publish_status()
        return self

    def shut_down(self, timeout_s: float | None = None) -> None:
        """Refuse new runs, abort the one in progress and wait (bounded) until it is
        recorded, then end the event streams. Safe to call more than once."""
        with self._lock:
            first = not self._stopping
            self._stopping = True
            active = self._active
            if active is not None:
                active.cancel.request("rig serve", "the daemon stopped")
        self._wake.set()
        if first:
            self._publish_status()
        if active is not None and active.thread is not None:
            if first:
                log.warning("stopping: aborting run %s", active.run_id)
            timeout_s = SHUTDOWN_WAIT_S if timeout_s is None else timeout_s
            active.thread.join(timeout_s)
            if active.thread.is_alive():
                log.error("run %s did not end within %g s of the abort", active.run_id, timeout_s)
        self.hub.close()

    def close(self) -> None:
        """Shut down, then close the devices (the stand stopped first), stop the
        simulated bench and release the station lock."""
        self.shut_down()
        with self._lock:
            if self._closed:
                return
            self._closed = True
        if self._watcher is not None:
            self._end_look()
            self._watcher.join(self._probe_timeout_s() + 5.0)
        self._stack.close()

    def _end_look(self) -> None:
        """Stopping: a presence look still waiting (an empty fixture, the line just
        opened) ends now, its probe closed under it — the one call the contract allows
        from another thread then (``rig.devices``, Threads); closing waits no heartbeat
        timeout."""
        with self._look_lock:
            if self._looking is not None:
                with contextlib.suppress(DeviceError):
                    self._looking.close()

    def _close_devices(self, devices: Devices) -> None:
        held = devices.lock.acquire(timeout=DEVICES_WAIT_S)  # a stuck run must not hang us
        try:
            devices.close_all("the daemon stopped")
        finally:
            if held:
                devices.lock.release()

    # ------------------------------------------------------------ status

    def _state(self) -> str:
        f, devices = self._fixture, self.devices
        if self._stopping:
            return "stopping"
        if devices is None:
            return "starting"
        if self._active is not None:
            return "aborting" if self._active.cancel.is_set() else "running"
        if devices.missing(stand=True, probe=True):
            return "device-error"
        if f.present is None:
            return "starting"
        if not f.present:
            return "waiting-for-probe"
        return "finished" if f.ran is not None else "ready"

    def status(self) -> dict[str, Any]:
        with self._lock:
            return {
                "state": self._state(),
                "station": self.config.name,
                "sim": self.sim,
                "auto_start": self.auto_start,
                "token_required": self.token is not None,
                "probe": self._fixture.to_dict(),
                "devices": self.devices.status() if self.devices else {},
                "run": self._active.to_dict() if self._active else None,
                "last_result": self._last,
                "since": self.started_at,
                "locale": self.config.daemon.locale,
                "end_sound": self.config.daemon.end_sound,
                "limits": dataclasses.asdict(self.config.limits),
                # the angles' keys in a result and their limit's key, for the page
                "angles": [{"label": q.label, "key": q.max_key, "limit": q.limit_key}
                           for q in ANGLES],
                "qualification": station_state(self.config).to_dict(),
                "seat_warning": warning(self._seat),
                "checks": check_state(self.config, self.store, seat_since_run=(
                    None if self._seat is None else self._seat.since_run)).to_dict(),
                **self.people.status(),
                "require_release": self.config.quality.require_release,
                "event_clients": self.hub.subscribers,
                "connections": None if self.gate is None else {
                    "open": self.gate.open, "max": self.gate.bound},
                "records": self.records.state,  # "full": starts are refused
                "records_disk": self.records.to_dict(),
                "version": __version__,
            }

    def probe_present(self) -> bool:
        with self._lock:
            return bool(self._fixture.present)

    def run_active(self) -> bool:
        with self._lock:
            return self._active is not None

    def _publish_status(self) -> None:
        self.hub.publish("status", self.status())

    def trends(
        self, since: str | None = None, serial_prefix: str | None = None
    ) -> tuple[stats.Stats, list[stats.RunPoint]]:
        """The trends across units of this station's records (rig runs stats)."""
        start = None if since is None else stats.since_text(since, "since")
        points = self.store.eol_points(start, serial_prefix, ("eol", "check"))
        return stats.compute(points), points

    def record(self, run_id: str) -> dict[str, Any]:
        """A run's record: from disk, or for the run in progress before it has a
        directory (its probe not identified yet), what the daemon knows of it."""
        with self._lock:
            active = self._active
            if active is not None and active.run_id == run_id:
                with contextlib.suppress(RigError):
                    return self.store.load(run_id)
                return {**active.to_dict(), "status": "running", "steps": []}
        try:
            return self.store.load(run_id)
        except RigError:
            raise NotFound(f"no run {run_id}") from None  # the records' path is not for clients

    # ------------------------------------------------------------ people

    def sign(self, run_id: str, act: Callable[..., dict[str, Any]], login: str, secret: str,
             reason: str) -> dict[str, Any]:
        """A signature on a run's record — ``act`` is rig.records.release's release or
        withdraw — by the signer's own credential or personal token, the report and PDF
        rendered again; returns the record as saved."""
        from rig.report import rewrite_report

        with self._lock:
            active = self._active
        if active is not None and active.run_id == run_id:
            raise Busy(f"run {run_id} is still running", run_id=run_id)
        try:
            record = act(self.store, run_id, self.accounts, login, secret, reason,
                         lambda files: rewrite_report(files, self.config.quality.pdf))
        except SignInRefused as exc:
            raise Unauthorized(f"not signed: {exc}") from None
        state = (record.get("summary") or {}).get("release")
        log.info("run %s: %s by %s", run_id, act.__name__, login)
        with self._lock:
            if self._last is not None and self._last.get("run_id") == run_id:
                self._last["release"] = state
        self._publish_status()
        return record

    # ------------------------------------------------------------ runs

    def start_run(self, options: RunOptions, again: bool = False) -> str:
        """Start a procedure; returns its run id once the run has begun (its record
        exists). Refused while another run is active (``Busy``, naming it), while the
        daemon stops, without a probe for a procedure that needs one, for a procedure that
        writes to a probe whose last run in this insertion reached a verdict unless
        ``again`` (``NotReady``), or when a device it needs cannot be opened
        (``Unavailable``, saying why)."""
        info = procedures.get(options.procedure)
        needs_stand, needs_probe = info.devices(options)
        devices = self.devices
        if self._stopping or devices is None:
            raise Unavailable("the daemon is stopping" if self._stopping else "starting up")
        if devices.missing(needs_stand, needs_probe):
            with devices.lock:  # try now rather than at the watcher's next attempt
                devices.open_missing(force=True)
            if problems := devices.missing(needs_stand, needs_probe):
                raise Unavailable("; ".join(problems))
        with self._lock:
            if self._stopping:
                raise Unavailable("the daemon is stopping")
            if self.records.full or self._catching_up:
                raise Unavailable(
                    f"the records disk is full ({self.records.problem}): free some space "
                    "on it; starts are refused until it has room" if self.records.full else
                    "the records are being brought up to date: try again in a moment",
                    retry_after_s=5)
            if self._active is not None:
                a = self._active
                what = f"run {a.run_id}" if a.run_id else "a run"
                raise Busy(
                    f"{what} ({a.options.procedure}"
                    + (f", step {a.step}" if a.step else "")
                    + ") is active: abort it or wait until it ends",
                    run_id=a.run_id, procedure=a.options.procedure,
                )
            if needs_probe and self._fixture.present is None:
                raise NotReady("the fixture has not been looked at yet: try again in a moment")
            if needs_probe and not self._fixture.present:
                raise NotReady(f"no probe in the fixture: {info.name} needs one")
            f = self._fixture
            if info.name in WRITING and f.ran_status in VERDICTS and not again:
                raise NotReady(
                    f"probe {f.serial or '(unidentified)'} has a verdict already (run {f.ran}: "
                    f"{f.ran_status}): remove it, or start with again = true to calibrate it "
                    "again", run_id=f.ran, status=f.ran_status)
            active = ActiveRun(options, needs_stand, needs_probe)
            self._active = active
            if needs_probe:
                self._fixture.handled = True
            active.thread = threading.Thread(
                target=self._run, args=(active,), name=f"rig serve: {info.name}", daemon=True
            )
            active.thread.start()
        if not active.started.wait(START_TIMEOUT_S):
            active.cancel.request("rig serve", f"did not begin within {START_TIMEOUT_S:g} s")
            raise Unavailable(f"the run did not begin within {START_TIMEOUT_S:g} s; cancelled")
        if active.start_error is not None:
            raise active.start_error
        assert active.run_id is not None
        return active.run_id

    def _run(self, active: ActiveRun) -> None:
        result: RunResult | None = None
        devices = self.devices
        assert devices is not None
        uses_devices = active.needs_stand or active.needs_probe
        try:
            with devices.lock if uses_devices else contextlib.nullcontext():
                if uses_devices:
                    devices.open_missing(force=True)
                    problems = devices.missing(active.needs_stand, active.needs_probe)
                    if problems:
                        raise Unavailable("; ".join(problems))
                result = procedures.execute(
                    active.options,
                    devices.config,
                    station=devices.station(),
                    cancel=active.cancel,
                    on_event=lambda event: self._on_event(active, event),
                    prompts=active.prompts,
                )
        except BaseException as exc:  # before the run began: the request fails with it
            if active.run_id is None:
                active.start_error = exc
            else:
                log.exception("run %s", active.run_id)
        finally:
            self._finish(active, result)

    def _on_event(self, active: ActiveRun, event: Event) -> None:
        """The runner's events (on the run's thread): noted for the status, published.
        Nothing here may break the run."""
        try:
            data = event.data
            with self._lock:
                if event.kind == "run_started":
                    active.run_id, active.started_at = event.run_id, event.time
                elif event.kind == "step_started":
                    active.step, active.progress, active.message = data.get("step"), None, None
                elif event.kind == "progress":  # a message stands until the next pose
                    active.progress, active.message = dict(data), None
                elif event.kind == "message":
                    active.message = data.get("text")
                elif event.kind == "prompt":
                    active.prompt = dict(data)
                    timeout = data.get("timeout_s")
                    active.prompt_deadline = None if not timeout else time.monotonic() + timeout
                elif event.kind == "prompt_ended":
                    active.prompt = active.prompt_deadline = None
            self.hub.publish(event.kind, event.to_dict())
            if event.kind == "step_ended" and self.sync is not None:
                self.sync.wake()  # a long run reaches the central store step by step
            if event.kind in ("prompt", "prompt_ended"):
                log.info("run %s: %s", event.run_id, _prompt_line(event.kind, data))
                self._publish_status()
            if event.kind == "run_started":
                log.info("run %s: %s started", event.run_id, active.options.procedure)
                active.started.set()
                self._publish_status()
        except Exception:
            log.exception("publishing event %s", event.kind)

    def _finish(self, active: ActiveRun, result: RunResult | None) -> None:
        devices = self.devices
        assert devices is not None
        with self._lock:
            if self._active is active:
                self._active = None
            if result is not None:
                self._last = result_summary(result)
                serial = self._last["serial"]
                f = self._fixture
                if active.needs_probe and f.present and f.serial in (None, serial):
                    f.serial = serial or f.serial
                    f.ran, f.ran_status, f.handled = result.run_id, result.status, True
        active.started.set()
        if result is not None:
            self.records.ran(dict(result.record))
            log.info("run %s: %s %s%s", result.run_id, result.record["procedure"],
                     result.status, f" ({result.error})" if result.error else "")
            device_error = result.status == "error" and result.exit_code == DeviceError.exit_code
            self._seat = seat_shift(self.config, self.store)
            try:
                self.metrics.observe_run(result.record, device_error)
            except Exception:  # metrics never break the daemon
                log.exception("metrics of run %s", result.run_id)
            if self.sync is not None:
                self.sync.wake()
            if device_error:
                # the devices may be in any state: open them afresh before the next run
                with devices.lock:
                    devices.close_all(f"closed after the device error of run {result.run_id}")
        self._publish_status()
        self._wake.set()

    def answer(self, run_id: str, prompt_id: str, answer: Any, by: str,
               account: str | None = None) -> str:
        """Answer the active run's question to the operator; refused (NotFound) for a run
        that is not active or a question it is not asking, (BadInput) for an answer that
        is not one it takes."""
        with self._lock:
            active = self._active
        if active is None or active.run_id != run_id:
            raise NotFound(f"run {run_id} is not running: it asks nothing")
        pending = active.prompts.pending()
        if pending is None or pending.id != prompt_id:
            raise NotFound(f"run {run_id} is not asking prompt {quoted(prompt_id)}")
        return active.prompts.answer(prompt_id, answer, by, account)

    def abort(self, run_id: str, by: str | None = None, reason: str | None = None,
              account: str | None = None) -> str:
        """Ask the active run to abort (the runner stops the stand and records it, with
        who asked and why)."""
        with self._lock:
            active = self._active
            if active is not None and active.run_id == run_id:
                active.cancel.request(by, reason or "aborted from the daemon", account)
                log.warning("run %s: abort requested by %s", run_id, by)
            else:
                active = None
        if active is None:
            try:
                status = self.store.load(run_id).get("status")
            except RigError:
                raise NotFound(f"no run {run_id}") from None
            raise Busy(f"run {run_id} is not running (it ended: {status})", run_id=run_id)
        self._publish_status()
        return run_id

    # ------------------------------------------------------------ the fixture

    def _probe_timeout_s(self) -> float:
        return drivers.probe(self.config.probe.driver).detect_timeout_s(self.config.probe)

    def _watch(self) -> None:
        while not self._stopping:
            try:
                self._poll()
            except Exception:  # the watcher must outlive anything one look can do
                log.exception("probe watcher")
            self._wake.wait(self.config.daemon.probe_poll_s)
            self._wake.clear()

    def _poll(self) -> None:
        devices = self.devices
        assert devices is not None
        with self._lock:
            if self._active is not None or self._stopping:
                return
        self._look_at_records()
        if not devices.lock.acquire(blocking=False):
            return  # a run has the devices
        try:
            changed = devices.open_missing()
            changed |= devices.check_stand()
            seen = None if devices.probe is None else self._look(devices.probe)
            if seen is not None and seen.identity is not None:
                self._check_interrupted(devices.probe, seen.identity.serial)
        finally:
            devices.lock.release()
        serial = self._observe(seen, changed)
        if serial is not None:
            try:
                operator = self.people.at_station() or {}
                if not operator and self.config.operator.require_identity:
                    raise NotReady("nobody has signed in at the station")
                options = RunOptions("eol", expected_serial=serial,
                                     requested_by=operator.get("name") or AUTO_START_BY,
                                     operator_account=operator.get("account"))
                self.start_run(options)
            except (DaemonError, RigError) as exc:
                log.warning("auto start for %s refused: %s", serial, exc)

    def _look_at_records(self) -> None:
        """The records' disk (``RecordsWatch``): its state published when it changes, and
        what the records owe done as soon as there is room, while no run can start."""
        changed = self.records.look()
        with self._lock:
            if self._active is not None or self._stopping:
                return
            self._catching_up = True
        try:
            for line in self.records.catch_up(self._interrupted.extend):
                log.warning("records: %s", line)
        finally:
            with self._lock:
                self._catching_up = False
        if changed:
            self._publish_status()

    def _record_unended_run(self) -> None:
        """Closing (the devices closed, the lock still held): a run whose thread never
        ended after the abort is recorded now, as the next start would find it, so that
        its run.json never says running."""
        active = self._active
        if active is None or active.thread is None or active.run_id is None:
            return
        active.thread.join(UNENDED_WAIT_S)
        if not active.thread.is_alive():
            return
        why = (f"the run did not end within {SHUTDOWN_WAIT_S:g} s of its abort when the "
               "daemon stopped")
        with contextlib.suppress(RigError):
            if close_unended(self.store, active.run_id, "rig serve", why):
                log.error("run %s: %s; recorded as interrupted", active.run_id, why)

    def _check_interrupted(self, probe: Probe, serial: str) -> None:
        """The first time the probe of an interrupted run is in the fixture, record what
        its active calibration is now (never in the way of the watcher's work)."""
        mine = [r for r in self._interrupted if r.serial == serial]
        if not mine:
            return
        self._interrupted = [r for r in self._interrupted if r.serial != serial]
        try:
            for line in check_probe(self.store, mine, probe, "rig serve"):
                log.warning("records: %s", line)
        except Exception as exc:
            log.warning("records: could not read the active calibration of %s: %s", serial, exc)

    def _look(self, probe: Probe) -> Seen | None:
        """What the fixture holds; None once the daemon is stopping (its look ended)."""
        with self._look_lock:
            if self._stopping:
                return None
            self._looking = probe
        try:
            try:
                present = probe.present(self._probe_timeout_s())
            finally:
                with self._look_lock:  # after _end_look's close, if there was one
                    self._looking = None
            if self._stopping:
                return None
            if not present:
                return Seen(False)
            return Seen(True, identity=probe.identify())
        except ProbeTimeout:  # its last heartbeat is recent, but it no longer answers
            return None if self._stopping else Seen(False)
        except Exception as exc:  # it answers, but not as its driver's probe with a valid serial
            return None if self._stopping else Seen(True, error=str(exc) or type(exc).__name__)

    def _observe(self, seen: Seen | None, changed: bool) -> str | None:
        """Update the fixture from one look; returns a serial to auto-start, if any."""
        events: list[tuple[str, dict[str, Any]]] = []
        with self._lock:
            f = self._fixture
            if seen is not None:
                at_start, self._looked = not self._looked, True
                serial = seen.identity.serial if seen.identity else None
                if not seen.present:
                    if f.present:
                        events.append(("probe_removed", {"serial": f.serial, "time": utc_now()}))
                    changed |= f.present is not False
                    self._fixture = f = Fixture(present=False)
                elif not f.present or (serial and f.serial and serial != f.serial):
                    self._fixture = f = Fixture(
                        present=True,
                        serial=serial,
                        firmware=seen.identity.firmware if seen.identity else None,
                        error=seen.error,
                        since=utc_now(),
                        handled=at_start,
                        note="in the fixture when the daemon started: no auto start"
                        if at_start and self.auto_start else None,
                    )
                    events.append(("probe_inserted", {"serial": serial, "time": f.since}))
                    changed = True
                elif (serial or f.serial, seen.error) != (f.serial, f.error):
                    f.serial, f.error = serial or f.serial, seen.error
                    if seen.identity:
                        f.firmware = seen.identity.firmware
                    changed = True
            auto = (
                self.auto_start
                and f.present
                and f.serial is not None
                and f.error is None
                and not f.handled
                and self._active is None
                and not self._stopping
                and not self.records.full  # it starts once there is room again
            )
        for kind, data in events:
            log.info("%s %s", kind.replace("_", " "), data["serial"] or "(unidentified)")
            self.hub.publish(kind, data)
        if changed:
            self._publish_status()
        return f.serial if auto else None

    def sim_probe(self, action: str, serial: str | None = None) -> dict[str, Any]:
        """Put a probe into the simulated fixture (``serial``: another probe), or take it
        out, as a person at the bench would; the watcher notices as it would on the line."""
        if self.bench is None:
            raise NotFound("this daemon drives real devices: there is no simulated probe")
        probe = self.bench.probe
        if action == "insert":
            if probe.present:
                raise NotReady(f"probe {probe.serial} is in the simulated fixture: remove it first")
            probe.insert(serial)
            self.bench.stand.seat_probe()
            with self._lock:
                # the daemon emptied the simulated fixture itself: a probe seen at its first
                # look was put in after start-up, so it is not "in the fixture at start"
                self._looked = True
        else:
            probe.remove()
        log.info("simulator: probe %s %s", probe.serial, "inserted" if probe.present else "removed")
        self._wake.set()
        return {"action": action, "serial": probe.serial, "present": probe.present}
