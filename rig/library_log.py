"""The libraries' own log lines, folded. pymodbus logs every failed request at ERROR (and
its frames as hex dumps); python-can and canopen their bus's troubles. The drivers turn
each failure into a typed error that says what happened, so in the daemon's log a silent
stand would otherwise be hundreds of ERROR lines saying it again.

``FoldLibraryLog`` (a handler filter) lets through one WARNING line per device and cause —
the cause is the library's message with its numbers and hex dumps taken out — and
counts the ones like it; after ``window_s`` the next one is let through again with that
count. A driver names the device its library speaks for around its requests
(``speaking_for``); a line from elsewhere is the library's own.
"""

from __future__ import annotations

import contextlib
import contextvars
import logging
import re
import time
from collections.abc import Callable, Iterator

LIBRARIES = ("pymodbus", "can", "canopen")
WINDOW_S = 3600.0  # a cause is said again, with how many were folded, after this long
MAX_CAUSE = 160

_device: contextvars.ContextVar[str | None] = contextvars.ContextVar("rig_device", default=None)
_HEX = re.compile(r"(0x[0-9a-fA-F]+[\s,]*)+|\b[0-9a-fA-F]{2}( [0-9a-fA-F]{2}){3,}\b")
_NUMBER = re.compile(r"\b\d+(\.\d+)?\b")


@contextlib.contextmanager
def speaking_for(device: str) -> Iterator[None]:
    """Library lines logged inside this block are about ``device`` (as messages name it:
    "stand at modbus-tcp 10.0.0.5:502")."""
    token = _device.set(device)
    try:
        yield
    finally:
        _device.reset(token)


def cause(message: str) -> str:
    """What a library line says, without what changes from one line to the next."""
    text = _NUMBER.sub("N", _HEX.sub("… ", message))
    text = " ".join(text.split()).rstrip(" ,;:…")
    return text if len(text) <= MAX_CAUSE else text[:MAX_CAUSE] + "…"


class FoldLibraryLog(logging.Filter):
    def __init__(self, window_s: float = WINDOW_S,
                 clock: Callable[[], float] = time.monotonic) -> None:
        super().__init__()
        self.window_s, self.clock = window_s, clock
        self._said: dict[tuple[str, str], tuple[float, int]] = {}  # → (when said, folded)
        self._last: dict[str, tuple[str, str]] = {}  # a library's last key, for "Repeating"

    def filter(self, record: logging.LogRecord) -> bool:
        library = record.name.split(".")[0]
        if library not in LIBRARIES:
            return True
        device = _device.get() or library
        message = record.getMessage()
        if message.strip().rstrip(".").lower() == "repeating":  # pymodbus's own folding
            key = self._last.get(device)
            if key in self._said:
                when, folded = self._said[key]
                self._said[key] = (when, folded + 1)
            return False
        key = (device, cause(message))
        self._last[device] = key
        now = self.clock()
        said = self._said.get(key)
        if said is not None and now - said[0] < self.window_s:
            self._said[key] = (said[0], said[1] + 1)
            return False
        more = "" if not said or not said[1] else f"; {said[1]} more like it before this"
        self._said[key] = (now, 0)
        record.levelno, record.levelname = logging.WARNING, "WARNING"
        record.msg = "%s: %s (%s%s; lines like it are counted, not logged, for %g min)"
        record.args = (device, key[1], library, more, self.window_s / 60)
        record.exc_info = record.exc_text = record.stack_info = None
        return True


def fold_library_logs(window_s: float = WINDOW_S) -> FoldLibraryLog:
    """Install the fold on every handler of the root logger (where the libraries' lines
    end up); returns it."""
    fold = FoldLibraryLog(window_s)
    for handler in logging.getLogger().handlers:
        handler.addFilter(fold)
    return fold
