"""What the probe clauses share (``rig.conform.probe`` and its writing clauses in
``rig.conform.probe_write``): the driver under test and the bench it runs on."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from calib.frames import Pose
from rig.clock import Clock
from rig.config import StationConfig
from rig.conform.kit import close_quietly, guarded
from rig.devices import Probe


class ProbeUnderTest:
    """The driver the probe clauses run against, and what they share: the simulated bench
    (None on hardware), the station's clock, ``hold`` (the probe in a pose: the simulated
    world, or the station's stand), the identity P0 read and the serial after each clause."""

    def __init__(self, open_probe: Callable[[], Probe], clock: Clock, bench: Any,
                 hold: Callable[[Pose], None], allow_write: bool, config: StationConfig) -> None:
        self.open_probe, self.clock, self.bench, self.hold = open_probe, clock, bench, hold
        self.allow_write, self.config = allow_write, config
        self.probe: Probe = open_probe()
        self.identity: Any = None
        self.serials: list[str] = []

    def identify(self) -> Any:
        if self.identity is None:
            self.identity = guarded(self.probe.identify, "identify()")
        return self.identity

    def reopen(self) -> None:
        """Close the driver and open it again: a fresh connection (no driver state left)."""
        close_quietly(self.probe)
        self.probe = self.open_probe()

    def field_ut(self) -> float:
        """The field's magnitude: the simulated world's, else the station's reference."""
        if self.bench is not None:
            return float(np.linalg.norm(self.bench.world.earth.vector_ut()))
        return self.config.earth.total_field_ut or 50.0

    def note_serial(self) -> None:
        self.serials.append(guarded(self.probe.identify, "identify()").serial)
