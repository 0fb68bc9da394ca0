"""The INC-3AM probe: object dictionary (``inc3am.eds``), calibration block, the CANopen
and serial transports, and the driver that implements ``rig.devices.Probe``.

``open_probe(config.probe, clock)`` gives a connected ``ProbeDriver``.
"""

from rig.probe.driver import ProbeDriver, SampleReader, endpoint, open_probe
from rig.probe.errors import ProbeError, ProbeRebooted, ProbeTimeout, SdoAbort, WriteBackError

__all__ = [
    "ProbeDriver",
    "ProbeError",
    "ProbeRebooted",
    "ProbeTimeout",
    "SampleReader",
    "SdoAbort",
    "WriteBackError",
    "endpoint",
    "open_probe",
]
