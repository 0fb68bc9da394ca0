"""The calibration stand over Modbus: the register map as data (``map``), the driver that
implements ``rig.devices.Stand`` (``driver``), its typed errors (``errors``) and the
trapezoidal motion profiles the driver and the simulated stand share (``motion``).

    from rig.stand import open_stand
    with open_stand(config, clock) as stand:
        stand.home()
        pose = stand.move_to(Pose(90.0, 30.0, 180.0))
"""

from rig.stand.driver import ModbusStand, open_stand
from rig.stand.map import RS3, StandMap, parse_map

__all__ = ["RS3", "ModbusStand", "StandMap", "open_stand", "parse_map"]
