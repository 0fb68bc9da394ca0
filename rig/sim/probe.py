"""The simulated INC-3AM probe, on CAN or on a serial line (see ``probe_core``).

``make_sim_probe(world, config.probe, config.sim.probe)`` is the probe the station config
asks for (``start()`` powers it up); ``sim.probe_config(config.probe)`` is the station's
probe config pointing at it (the CAN channel, or the serial pty).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from calib.model import ProbeCoefficients
from calib.synthetic import draw_probe_truth
from rig.config import ProbeConfig, ProbeFaults, SimProbeConfig
from rig.devices import validate_serial
from rig.sim.probe_can import SimCanProbe
from rig.sim.probe_core import ProbeStats, SimProbe
from rig.sim.probe_serial import SimSerialProbe
from rig.sim.world import EarthField, World

# The simulated station's master probe (rig qualify --sim), when the config names none.
SIM_MASTER_SERIAL = "PR-000900"

__all__ = [
    "ProbeFaults",
    "ProbeStats",
    "SimCanProbe",
    "SimProbe",
    "SimSerialProbe",
    "certificate",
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


def certificate(serial: str, earth: EarthField) -> ProbeCoefficients:
    """A simulated probe's certificate: its exact coefficients against its housing (the
    truth its errors are drawn from, ``SimProbe.truth``), as a calibration lab would issue
    them for a master probe."""
    number = int(validate_serial(serial, "master probe serial")[3:])
    truth = draw_probe_truth(np.random.default_rng(number))
    exact = truth.coefficients(earth.dip_deg, earth.total_field_ut, serial)
    return ProbeCoefficients(
        exact.accelerometer, exact.magnetometer, exact.reference, "certificate", serial,
        {"issued_by": "the simulated calibration lab (rig --sim)"},
    )
