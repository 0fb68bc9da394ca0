"""Why the sleeve failed: device errors (exit code 3), each naming what was being done."""

from __future__ import annotations

from rig.errors import DeviceError


class SleeveError(DeviceError):
    """The sleeve did not do what it was asked."""


class SleeveNoAnswer(SleeveError):
    """The sleeve does not answer (its own watchdog holds it off 30 s later)."""


class SleeveAlarm(SleeveError):
    """The sleeve latched an alarm: heater and cooler are off."""

    def __init__(self, code: int, meaning: str, what: str) -> None:
        self.code, self.meaning = code, meaning
        super().__init__(f"{what}: the sleeve raised alarm {code} ({meaning}); it holds off")
