"""The simulated INC-3AM probe, on CAN or on a serial line (see ``probe_core``).

``make_sim_probe(world, config.probe, config.sim.probe)`` is the probe the station config
asks for (``start()`` powers it up); ``sim.probe_config(config.probe)`` is the station's
probe config pointing at it (the CAN channel, or the serial pty).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from rig.config import ProbeConfig, ProbeFaults, SimProbeConfig
from rig.sim.probe_can import SimCanProbe
from rig.sim.probe_core import ProbeStats, SimProbe
from rig.sim.probe_serial import SimSerialProbe
from rig.sim.world import World

__all__ = [
    "ProbeFaults",
    "ProbeStats",
    "SimCanProbe",
    "SimProbe",
    "SimSerialProbe",
    "make_sim_probe",
]


def make_sim_probe(
    world: World,
    probe: ProbeConfig,
    settings: SimProbeConfig,
    records_dir: Path,
    can_interface: str = "virtual",
    can_channel: str | None = None,
) -> SimCanProbe | SimSerialProbe:
    """The simulated probe (not yet started) on the transport ``probe.interface`` names,
    its EEPROM in ``settings.state_dir`` or else ``<records_dir>/.sim-probe``. On CAN it
    uses ``can_interface`` (``virtual``: in-process; socketcan with a vcan channel reaches
    other processes) at the configured bit rate and node id."""
    if settings.state_dir is None:
        settings = dataclasses.replace(settings, state_dir=Path(records_dir) / ".sim-probe")
    if probe.interface == "serial":
        return SimSerialProbe(world, settings, node_id=probe.can.node_id)
    return SimCanProbe(
        world,
        settings,
        can_interface=can_interface,
        channel=can_channel,
        bitrate=probe.can.bitrate,
        node_id=probe.can.node_id,
    )
