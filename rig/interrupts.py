"""Work that an interrupt must not cut in half: a second Ctrl-C / SIGTERM (which
interrupts a run at once, see ``rig.cli.run.cancel_on_signals``) is deferred to the end of
a ``critical`` section instead.

The sections are the calibration write into the probe's EEPROM (a write cut by an
interrupt could leave the new block active with a record that says it was not) and the
record keeping around a run (``run.json`` and the index must agree, and the outcome must
be printed). Signals are delivered to the main thread only, so only sections on the main
thread count; elsewhere (the daemon's run threads) ``critical`` changes nothing.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterator


class SignalInterrupt(KeyboardInterrupt):
    """An interrupt by a signal (the second SIGINT or SIGTERM of a run); its text names the
    signal, so the record says which one ended the run."""


def interrupted_by(signal_name: str) -> SignalInterrupt:
    return SignalInterrupt(f"interrupted by {signal_name} (a second one: the run was cut)")


class _State:
    def __init__(self) -> None:
        self.sections: list[str] = []  # what the open sections protect, outermost first
        self.pending: str | None = None  # the signal that came during a section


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
