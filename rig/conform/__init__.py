"""The conformance kit: runs the ``rig.devices`` contract against a driver and reports each
clause passed or failed with its evidence (``rig devices conform``).

With ``sim`` the driver is connected to its own simulator on a simulated bench started for
the purpose (records and EEPROM images in a throw-away directory); the kit then also sets
the simulated world (a probe held level, on its side…) and the simulator's faults (a
silent probe, a write that fails its check, a stand that stops answering). Without it the
driver talks to the hardware of the station config, read-only unless ``allow_write``: the
clauses that need the simulator or a write are reported as skipped, with why.

Every call into the driver runs under a wall-time watchdog, so a driver that hangs fails
its clause instead of hanging the kit. Clause numbers are the ones ``rig.devices`` cites.

Its rooms: ``kit`` (clauses, the report, the watchdog, what a driver holds), ``probe`` and
``probe_write`` (the probe clauses, those that write apart), ``stand`` (the stand clauses).
"""

from rig.conform.kit import Clause, ClauseFailed, Report
from rig.conform.probe import conform_probe
from rig.conform.stand import conform_stand

__all__ = ["Clause", "ClauseFailed", "Report", "conform_probe", "conform_stand"]
