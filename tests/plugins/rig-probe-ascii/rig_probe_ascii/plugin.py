"""The object rig's entry point ``rig.probes: ascii`` loads (see ``rig.drivers``): cheap to
import — the driver and the simulator are imported when they are used."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rig_probe_ascii.driver import AsciiSettings

if TYPE_CHECKING:
    from calib.model import ProbeCoefficients
    from rig.clock import Clock
    from rig.config import ProbeConfig, StationConfig
    from rig.sim.world import World
    from rig_probe_ascii.driver import AsciiProbe
    from rig_probe_ascii.sim import SimAsciiProbe


class AsciiPlugin:
    name = "ascii"
    title = "ASCII-9: line-oriented ASCII over serial ($…*hh lines)"
    settings = AsciiSettings  # [probe.ascii]

    def _settings(self, config: ProbeConfig) -> AsciiSettings:
        return config.settings if isinstance(config.settings, AsciiSettings) else AsciiSettings()

    def endpoint(self, config: ProbeConfig) -> str:
        return f"ascii {self._settings(config).port or '(no port)'}"

    def detect_timeout_s(self, config: ProbeConfig) -> float:
        from rig_probe_ascii.driver import detect_timeout_s

        return detect_timeout_s(self._settings(config))

    def open(
        self, config: ProbeConfig, clock: Clock, *, require_present: bool = True
    ) -> AsciiProbe:
        from rig_probe_ascii.driver import open_probe

        return open_probe(self._settings(config), config.sample_rate_hz, clock,
                          require_present=require_present)

    def simulate(self, world: World, config: StationConfig, **_: Any) -> SimAsciiProbe:
        from rig_probe_ascii.sim import SimAsciiProbe

        settings = config.sim.probe  # serial, noise, ambient, state_dir, reply latency
        state = settings.state_dir or Path(config.records_dir) / ".sim-probe"
        return SimAsciiProbe(world, dataclasses.replace(settings, state_dir=state), state)

    def certificate(self, serial: str, dip_deg: float, total_field_ut: float) -> ProbeCoefficients:
        from rig_probe_ascii.sim import certificate

        return certificate(serial, dip_deg, total_field_ut)


DRIVER = AsciiPlugin()
