"""The INC-3AM object dictionary: the EDS shipped beside this module, and its indices.

``inc3am.eds`` is the one definition of the objects (probe-interface.md as data); the
station, the simulated probe and CANopen tools all read it. Both transports carry the
same objects with the same little-endian encodings, so the codec for any object is the
EDS entry's (``variable(od, index, sub).decode_raw``).
"""

from __future__ import annotations

import copy
import functools
from importlib import resources

import canopen
from canopen.objectdictionary import ObjectDictionary, ODRecord, ODVariable

EDS_NAME = "inc3am.eds"
DEFAULT_NODE_ID = 0x21

DEVICE_TYPE = 0x1000
DEVICE_NAME = 0x1008
SOFTWARE_VERSION = 0x100A
HEARTBEAT_TIME = 0x1017
IDENTITY = 0x1018  # :01 vendor, :02 product, :03 revision, :04 serial number
RAW = 0x2000  # :01..03 acc, :04..06 mag, :07 temperature (0.01 °C), :08 counter
CALIBRATED = 0x2001  # :01..03 gravity g, :04..06 field µT (REAL32, the active slot)
SENSITIVITY = 0x2100  # :01 counts per g, :02 counts per µT
SAMPLE_RATE = 0x2200
SLOT_A = 0x2300
SLOT_B = 0x2301
ACTIVE_SLOT = 0x2302  # 0 none, 1 A, 2 B
ACTIVE_CRC = 0x2303
LARGEST_BLOCK = 0x2304  # bytes a slot accepts: 120 before firmware 2.5, 424 from 2.5

INC3AM_DEVICE_TYPE = 0x0000019A  # CiA 410 inclinometer
SLOT_INDEX = {1: SLOT_A, 2: SLOT_B}
SLOT_NAMES = {0: "none", 1: "A", 2: "B"}

# The streaming PDOs as the datasheet fixes them: (COB-ID base, mapped (index, sub)).
TPDO_LAYOUT: dict[int, tuple[int, tuple[tuple[int, int], ...]]] = {
    1: (0x180, ((RAW, 1), (RAW, 2), (RAW, 3), (RAW, 8))),
    2: (0x280, ((RAW, 4), (RAW, 5), (RAW, 6), (RAW, 8))),
    3: (0x380, ((RAW, 7), (RAW, 8))),
}

# SDO abort codes the INC-3AM uses beyond the generic ones (CiA 301).
ABORT_BLOCK_REFUSED = 0x08000020  # a malformed calibration block or a bad CRC
ABORT_BUSY = 0x08000021  # "because of local control": busy, try again
ABORT_INVALID_SLOT = 0x08000022  # activating a slot that holds no valid block
ABORT_NO_DATA = 0x08000024


def load_od(node_id: int = DEFAULT_NODE_ID) -> ObjectDictionary:
    """A fresh object dictionary of the shipped EDS ($NODEID resolved): a copy of the one
    parsed once (a parse is 12 ms, a copy 3; every driver and simulated probe takes one,
    and each may change its own)."""
    return copy.deepcopy(_parsed_od(node_id))


@functools.cache
def _parsed_od(node_id: int) -> ObjectDictionary:
    with resources.files("rig.probe").joinpath(EDS_NAME).open("r", encoding="ascii") as f:
        return canopen.import_od(f, node_id)


def variable(od: ObjectDictionary, index: int, subindex: int) -> ODVariable:
    """The entry at index:sub; ``KeyError`` if the INC-3AM has no such object."""
    obj = od[index]
    if isinstance(obj, ODVariable):
        if subindex != 0:
            raise KeyError(f"0x{index:04X} has no sub-index {subindex}")
        return obj
    if not isinstance(obj, ODRecord):
        raise KeyError(f"0x{index:04X} is not a variable or a record")
    return obj[subindex]


def where(index: int, subindex: int) -> str:
    return f"0x{index:04X}:{subindex:02X}"
