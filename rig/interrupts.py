"""Signals, from rig's first line to its exit.

Until a command installs handlers of its own (a run's safe abort,
``rig.cli.run.cancel_on_signals``; the daemon's shutdown), SIGINT and SIGTERM are
``on_signal``'s, installed by ``rig.__main__`` before anything else is imported: the
signal interrupts what is being done (loading the command, reading the config, the
command's own work) and ``answer`` gives the one answer — exit code 4 and, with
``--json``, one JSON object — unless the command's outcome is out already (``answered``),
after which a signal changes nothing.

Work that an interrupt must not cut in half: a second Ctrl-C / SIGTERM (which
interrupts a run at once) is deferred to the end of a ``critical`` section instead.

The sections are the calibration write into the probe's EEPROM (a write cut by an
interrupt could leave the new block active with a record that says it was not) and the
record keeping around a run (``run.json`` and the index must agree, and the outcome must
be printed). Signals are delivered to the main thread only, so only sections on the main
thread count; elsewhere (the daemon's run threads) ``critical`` changes nothing.
"""

from __future__ import annotations

import contextlib
import json
import signal
import sys
import threading
from collections.abc import Iterator, Sequence


class SignalInterrupt(KeyboardInterrupt):
    """An interrupt by a signal (the second SIGINT or SIGTERM of a run); its text names the
    signal, so the record says which one ended the run."""


def interrupted_by(signal_name: str) -> SignalInterrupt:
    return SignalInterrupt(f"interrupted by {signal_name} (a second one: the run was cut)")


class _State:
    def __init__(self) -> None:
        self.sections: list[str] = []  # what the open sections protect, outermost first
        self.pending: str | None = None  # the signal that came during a section
        self.signal: str | None = None  # the signal on_signal turned into an interrupt
        self.answered = False  # the command's outcome is out: a signal changes nothing


_state = _State()


def _on_main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


@contextlib.contextmanager
def critical(what: str, *, interrupt_after: bool = True) -> Iterator[None]:
    """Run the block to its end whatever interrupt comes meanwhile. An interrupt deferred
    during the outermost section is raised (``KeyboardInterrupt``) when it ends, unless
    an exception is already leaving it or ``interrupt_after`` is False (the section ends
    the work anyway, as the record keeping after a run does)."""
    if not _on_main_thread():
        yield
        return
    _state.sections.append(what)
    leaving = True
    try:
        yield
        leaving = False
    finally:
        _state.sections.pop()
        if not _state.sections and _state.pending:
            pending, _state.pending = _state.pending, None
            if interrupt_after and not leaving:
                raise interrupted_by(pending)


@contextlib.contextmanager
def interruptible() -> Iterator[None]:
    """Inside a critical section, a block that interrupts may cut again (the procedure
    a run executes, inside the runner's record keeping). An interrupt deferred before it
    is raised on entry."""
    if not _on_main_thread():
        yield
        return
    outer, _state.sections = _state.sections, []
    try:
        if _state.pending:
            pending, _state.pending = _state.pending, None
            raise interrupted_by(pending)
        yield
    finally:
        _state.sections = outer


def interrupt(signal_name: str = "SIGINT") -> str | None:
    """What a signal handler calls to interrupt: raises ``SignalInterrupt`` (a
    ``KeyboardInterrupt`` naming the signal) at once, or, inside a critical section, defers
    it and returns what is being finished."""
    if _on_main_thread() and _state.sections:
        _state.pending = signal_name
        return _state.sections[-1]
    raise interrupted_by(signal_name)


# ------------------------------------------------------------------ until a command takes over

RUN_COMMANDS = ("eol", "run", "thermal")  # their --json answer is a run's (run_id null)
SIGNALS = (signal.SIGINT, signal.SIGTERM)


def on_signal(signum: int, frame: object) -> None:
    """rig's handler of SIGINT and SIGTERM while no command has its own: an interrupt
    (``SignalInterrupt``, a ``KeyboardInterrupt``) that names the signal, answered at the
    top (``answer``); nothing once one has been raised or the outcome is out."""
    if _state.answered or _state.signal is not None:
        # the outcome is out, or an interrupt is already on its way to ``answer`` (every
        # handler on the way re-raises it): a second one would only cut that way short
        return
    _state.signal = signal.Signals(signum).name
    raise SignalInterrupt(f"interrupted by {_state.signal}")


def install() -> None:
    """``on_signal`` for SIGINT and SIGTERM (``rig.__main__``, before the command loads)."""
    _state.signal, _state.answered = None, False
    for s in SIGNALS:
        signal.signal(s, on_signal)


def answered() -> None:
    """The command's outcome is out (its JSON answer, a run's verdict): from now on a
    signal changes neither it nor the exit code."""
    _state.answered = True


def answer(argv: Sequence[str]) -> int:
    """The answer to an interrupt no command handled, given once: a line on stderr and,
    with ``--json``, one JSON object on stdout (for ``rig eol``/``run``/``thermal`` the
    answer of a run that never began: ``run_id`` null). Returns the exit code, 4."""
    if _state.answered:  # one answer, however many signals come
        return 4
    _state.answered = True  # first: a signal meanwhile cuts nothing (on_signal)
    name = _state.signal or "SIGINT"  # a bare KeyboardInterrupt is a Ctrl-C
    command = next((a for a in argv if not a.startswith("-")), None)
    if command in RUN_COMMANDS:
        message = f"interrupted by {name} before the run began: nothing was done"
        doc: dict[str, object] = {
            "run_id": None, "procedure": command if command != "run" else None,
            "serial": None, "verdict": "aborted", "exit_code": 4, "error": message,
            "reason": message, "coefficients_written": False}
    else:
        message = f"interrupted by {name}: the command stopped before it finished"
        doc = {"error": message, "exit_code": 4, "interrupted_by": name}
    if "--json" in argv:
        sys.stdout.write(json.dumps(doc) + "\n")
        sys.stdout.flush()
    sys.stderr.write(f"error: {message}\n")
    sys.stderr.flush()
    return 4
