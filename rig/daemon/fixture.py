"""What the daemon's probe watcher knows of the fixture: the probe in it (``Fixture``) and
one look at it (``Seen``)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from rig.devices import ProbeIdentity


@dataclass
class Fixture:
    """What the watcher knows of the fixture. ``present`` None: not looked yet."""

    present: bool | None = None
    serial: str | None = None
    firmware: str | None = None
    error: str | None = None  # the probe answers but could not be identified
    since: str | None = None
    handled: bool = False  # no auto start for this insertion (it was run, or was there at start)
    ran: str | None = None  # the last run on this insertion
    ran_status: str | None = None  # how it ended
    note: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return {k: v for k, v in dataclasses.asdict(self).items() if k != "handled"}


@dataclass(frozen=True)
class Seen:
    """One look at the fixture."""

    present: bool
    identity: ProbeIdentity | None = None
    error: str | None = None
