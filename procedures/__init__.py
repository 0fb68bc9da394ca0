"""procedures: what the station does, in order, as plain functions of a ``Context``.

``PROCEDURES`` lists what `rig run` and the daemon can run, with the devices each needs
and whether it works on the artifacts of an earlier run (``--run RUN_ID``).
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

from procedures.capture import capture
from procedures.check import check, simulated_standard
from procedures.eol import eol
from procedures.fit import fit
from procedures.gauge import gauge
from procedures.identify import identify
from procedures.qualify import qualify, simulated_master
from procedures.thermal import thermal
from procedures.verify import verify
from procedures.write import write
from rig import runner
from rig.clock import Clock, WallClock
from rig.config import StationConfig
from rig.devices import Probe
from rig.errors import BadInput, RigError
from rig.files import (
    SimulatedDisk,
    check_free_space,
    simulate_clock_step,
    simulate_disk,
)
from rig.interrupts import interruptible
from rig.prompts import Prompts
from rig.records import Interrupted, RecordStore, check_probe, reconcile
from rig.records.journal import Journal
from rig.records.reconcile import recover_journal
from rig.report import write_report
from rig.runner import Context, EventSink, Procedure, RunOptions, RunResult
from rig.station import Station, open_station, station_lock


def _then(*steps: Callable[[Context], None]) -> Callable[[Context], None]:
    def run(ctx: Context) -> None:
        for step in steps:
            step(ctx)
            if ctx.failed:
                return

    return run


def _verify_again(ctx: Context) -> None:
    # offline it is pure computation on saved captures: no probe to identify
    if not ctx.options.offline:
        identify(ctx)
    verify(ctx)


@dataclass(frozen=True)
class ProcedureInfo:
    name: str
    run: Callable[[Context], None]
    summary: str
    stand: bool  # needs the stand
    probe: bool  # needs the probe
    parent: Literal["none", "required"]  # works on an earlier run's artifacts
    steps: tuple[str, ...]  # the steps it records, in order (for "step k of n")

    def inputs(self, options: RunOptions) -> tuple[str, ...]:
        """The artifacts this procedure takes from the run it works on (or its parents)."""
        if self.name == "fit":
            return ("captures.csv",)
        if self.name == "verify":
            return ("coefficients.json", "validation.csv") if options.offline else (
                "coefficients.json",)
        if self.name == "write":
            return ("coefficients.json",)
        return ()

    def step_names(self, options: RunOptions) -> tuple[str, ...]:
        """The steps a run with these options records, in order."""
        if self.name == "gauge":
            repeats = tuple(f"repeat-{k}" for k in range(1, (options.repeat or 0) + 1))
            return ("identify", *repeats, "gauge")
        return self.steps

    def devices(self, options: RunOptions) -> tuple[bool, bool]:
        """(stand, probe) this procedure needs with these options."""
        if self.name == "verify" and options.offline:
            return False, False
        return self.stand, self.probe


PROCEDURES = {
    p.name: p
    for p in (
        ProcedureInfo("eol", eol, "identify → capture → fit → verify → write", True, True, "none",
                      ("identify", "capture", "fit", "verify", "write")),
        ProcedureInfo("identify", identify, "read the probe's identity and active calibration",
                      False, True, "none", ("identify",)),
        ProcedureInfo("capture", _then(identify, capture),
                      "capture the calibration pose set into captures.csv", True, True, "none",
                      ("identify", "capture")),
        ProcedureInfo("fit", fit, "fit coefficients to the captures of --run (no devices)",
                      False, False, "required", ("fit",)),
        ProcedureInfo("verify", _verify_again,
                      "verify the coefficients of --run on the validation poses "
                      "(--offline: on its saved validation captures, no devices)",
                      True, True, "required", ("identify", "verify")),
        ProcedureInfo("write", _then(identify, write),
                      "write the verified coefficients of --run to the probe (the as-left "
                      "check moves the stand)", True, True,
                      "required", ("identify", "write")),
        ProcedureInfo("qualify", qualify,
                      "qualify the station with its master probe: the seat's tilt by roll "
                      "reversal, the stand's offsets and repeatability, the master against "
                      "its certificate", True, True, "none",
                      ("identify", "capture", "turn", "capture-turned", "qualify")),
        ProcedureInfo("gauge", gauge,
                      "gauge study: the master probe's EOL --repeat N times, nothing "
                      "written; the repeatability of each verification measurement (%GRR)",
                      True, True, "none", ("identify", "repeat-k", "gauge")),
        ProcedureInfo("check", check,
                      "intermediate check with the check standard: the seat's field and tilt, "
                      "the stand's zero offsets and geometry against the qualification's; a "
                      "failed check puts the calibrations since the last good one under review",
                      True, True, "none", ("identify", "capture", "check")),
        ProcedureInfo("thermal", thermal,
                      "temperature calibration in the thermal sleeve: a tour at each "
                      "temperature → fit polynomials → verify at each validation "
                      "temperature → write a layout-2 block; the sleeve left off",
                      True, True, "none",
                      ("identify", "firmware", "plateau T", "validate T", "fit", "verify",
                       "write")),
    )
}
# procedures of the station's reference probes: on a simulated bench, the config that puts
# the simulator's master (or check standard) in the fixture
SIMULATED_REFERENCE = {"qualify": simulated_master, "gauge": simulated_master,
                       "check": simulated_standard}


def get(name: str) -> ProcedureInfo:
    if name not in PROCEDURES:
        raise BadInput(f"unknown procedure {name!r} (expected one of: {', '.join(PROCEDURES)})")
    return PROCEDURES[name]


def check_inputs(info: ProcedureInfo, options: RunOptions, store: RecordStore) -> None:
    """Refuse, before any run is recorded, a rerun whose earlier run (with the runs it came
    from) lacks what the procedure works on: there is nothing to do."""
    names = info.inputs(options)
    if not names or options.parent_run is None:
        return
    dirs, run_id, seen = [], options.parent_run, set()
    while run_id is not None and run_id not in seen:
        seen.add(run_id)
        dirs.append(store.find(run_id))
        run_id = store.load(run_id).get("parent_run")
    missing = [n for n in names if not any((d / n).exists() for d in dirs)]
    if missing:
        raise BadInput(
            f"run {options.parent_run} (and the runs it came from) has no "
            f"{' and no '.join(missing)}: nothing to {info.name}"
        )


def execute(
    options: RunOptions,
    config: StationConfig,
    *,
    sim: bool = False,
    station: Station | None = None,
    cancel: threading.Event | None = None,
    on_event: EventSink | None = None,
    on_note: Callable[[str], None] | None = None,
    prompts: Prompts | None = None,
) -> RunResult:
    """Run one procedure as `rig run`, `rig eol` and the daemon do: check the options, open
    the devices it needs (or use the open ``station``, as the daemon does), run and record
    it, write the report. Without an open station, the station lock is held throughout and
    the records are reconciled first (runs a killed process left become ``interrupted``);
    ``on_note`` hears what that found, a line each. ``prompts`` is where the front end
    answers the operator prompts; on a simulated bench an answered prompt also runs the
    bench's fixture action for it."""
    info = get(options.procedure)
    if info.parent == "required" and options.parent_run is None:
        raise BadInput(f"procedure {info.name} works on an earlier run: give --run RUN_ID")
    if info.parent == "none" and options.parent_run is not None:
        raise BadInput(f"procedure {info.name} does not take an earlier run (--run)")
    needs_stand, needs_probe = info.devices(options)
    store = RecordStore.of(config)  # with a central store, saves queue the run too
    if sim or (station is not None and station.bench is not None):
        _simulate_records(config)
    # refused before anything is done: a run whose records have no room
    check_free_space(store.root, int(config.records.min_free_mb * 1e6),
                     config.records.min_free_inodes)
    Journal(store.root).prepare()  # where the outcome goes if the disk fills meanwhile
    check_inputs(info, options, store)

    questions = prompts or Prompts()

    def go(
        config: StationConfig, clock: Clock, st: Station | None, procedure: Procedure = info.run
    ) -> RunResult:
        if st is not None and st.bench is not None:
            questions.on_answer(st.bench.prompt_answered)
        return runner.run(
            procedure, options, config, clock, store,
            stand=st.stand if st and needs_stand else None,
            probe=st.probe if st and needs_probe else None,
            cancel=cancel, on_event=on_event, finalize=write_report, prompts=questions,
        )

    if station is not None:  # the daemon: it holds the lock and reconciled at its start
        for line in recover_journal(store, "rig serve"):
            (on_note or (lambda text: None))(line)
        config = station.config
        if station.bench is not None and info.name in SIMULATED_REFERENCE:
            config = SIMULATED_REFERENCE[info.name](config)
        return go(config, station.clock, station)
    if sim and info.name in SIMULATED_REFERENCE:
        config = SIMULATED_REFERENCE[info.name](config)
    note = on_note or (lambda text: None)
    with station_lock(config, f"rig {info.name}", devices=not sim):
        found = reconcile(store, by=f"rig {info.name}")
        for line in found.notes():
            note(line)
        if not (needs_stand or needs_probe):
            return go(config, WallClock(), None)
        with contextlib.ExitStack() as stack:
            try:
                with interruptible():  # a second Ctrl-C need not wait for a device's timeout
                    st = stack.enter_context(
                        open_station(config, sim=sim, stand=needs_stand, probe=needs_probe)
                    )
            except (RigError, KeyboardInterrupt) as exc:
                # every attempt is a record: one whose devices would not open says why
                return go(config, WallClock(), None, _could_not_open(exc))
            if found.interrupted and st.probe is not None:
                _check_probe(store, found.interrupted, st.probe, f"rig {info.name}", note)
            return go(st.config, st.clock, st)


def _simulate_records(config: StationConfig) -> None:
    """The simulated bench's records faults (``[sim.records]``): a disk that fills, a
    wall clock stepped."""
    faults = config.sim.records
    disk = None
    if faults.free_mb is not None or faults.full_at is not None:
        free = 2**62 if faults.free_mb is None else int(faults.free_mb * 1e6)
        disk = SimulatedDisk(free, faults.full_at)
    simulate_disk(disk)
    simulate_clock_step(faults.clock_step_s)


def _could_not_open(error: BaseException) -> Procedure:
    def run(ctx: Context) -> None:
        with ctx.step("open devices"):
            raise error

    return run


def _check_probe(
    store: RecordStore,
    interrupted: Sequence[Interrupted],
    probe: Probe,
    by: str,
    note: Callable[[str], None],
) -> None:
    # what the probe says is a note on an old record: it must never stop the new run
    try:
        for line in check_probe(store, interrupted, probe, by):
            note(line)
    except Exception as exc:
        note(f"could not read the probe's active calibration for the interrupted runs: {exc}")
