"""What can go wrong with the stand, as types a procedure (and an operator) can act on.

All are ``DeviceError`` (exit code 3) except ``PoseOutsideTravel``, which is bad input
(exit code 2): it is refused before anything moves.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from rig.errors import BadInput, DeviceError


class StandError(DeviceError):
    """The stand did not do what was asked (after the retries, where retrying makes sense)."""


class NoAnswer(StandError):
    """No (valid) answer to a request within the timeout, every attempt."""

    def __init__(
        self, request: str, endpoint: str, device_id: int, timeout_s: float, attempts: int
    ) -> None:
        self.request, self.endpoint, self.device_id = request, endpoint, device_id
        self.timeout_s, self.attempts = timeout_s, attempts
        tries = "1 attempt" if attempts == 1 else f"{attempts} attempts"
        super().__init__(
            f"{request}: no answer from the stand (device id {device_id}) at {endpoint} "
            f"within {timeout_s:g} s ({tries})"
        )


class StandLimping(StandError):
    """Too many of the last requests failed (no answer, busy, connection lost), even if the
    retries got each one through: the run would limp on without end."""


class ConnectionLost(StandError):
    """The connection to the stand cannot be opened, or broke and could not be reopened."""


class ExceptionReply(StandError):
    """The stand answered with a Modbus exception."""

    def __init__(self, request: str, code: int, meaning: str) -> None:
        self.request, self.code, self.meaning = request, code, meaning
        super().__init__(f"{request}: the stand answered Modbus exception {code} ({meaning})")


class BadReply(StandError):
    """An answer that does not fit the request (wrong size, impossible value)."""


@dataclass(frozen=True)
class AxisAlarm:
    axis: str
    code: int
    meaning: str

    def __str__(self) -> str:
        return f"{self.axis}: alarm {self.code} ({self.meaning})"


class StandAlarm(StandError):
    """One or more axes are in alarm (over-travel, stall, drive fault, emergency stop).

    Never retried: an alarm needs someone to look at the stand, then ``reset_alarms``.
    """

    def __init__(self, alarms: Sequence[AxisAlarm], context: str = "") -> None:
        if not alarms:
            raise ValueError("StandAlarm needs at least one alarm")
        self.alarms = tuple(alarms)
        first = self.alarms[0]
        self.axis, self.code, self.meaning = first.axis, first.code, first.meaning
        what = "; ".join(str(a) for a in self.alarms)
        super().__init__(f"{context}: stand alarm — {what}" if context else f"stand alarm — {what}")


class NotHomed(StandError):
    """A move was asked of axes that are not homed (home the stand first)."""

    def __init__(self, axes: Sequence[str], context: str = "") -> None:
        self.axes = tuple(axes)
        names = ", ".join(self.axes)
        prefix = f"{context}: " if context else ""
        super().__init__(f"{prefix}not homed: {names} (home the stand first)")


class MoveTimeout(StandError):
    """The axes did not reach their targets in time (the stand has been stopped)."""


class PoseOutsideTravel(BadInput):
    """A pose the stand cannot reach; refused before anything moves."""

    def __init__(self, axis: str, value_deg: float, travel_deg: tuple[float, float] | None) -> None:
        self.axis, self.value_deg, self.travel_deg = axis, value_deg, travel_deg
        if travel_deg is None:
            reason = "not a finite angle"
        else:
            reason = f"outside its travel {travel_deg[0]:g}° … {travel_deg[1]:g}°"
        super().__init__(f"{axis} {value_deg!r}° is {reason}")
