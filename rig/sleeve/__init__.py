"""The thermal sleeve TS-150 (thermal-sleeve-modbus.md): a Modbus device like the stand."""

from rig.sleeve.driver import ModbusSleeve, SleeveStatus, open_sleeve
from rig.sleeve.errors import SleeveAlarm, SleeveError, SleeveNoAnswer

__all__ = [
    "ModbusSleeve", "SleeveAlarm", "SleeveError", "SleeveNoAnswer", "SleeveStatus",
    "open_sleeve",
]
