"""The simulated INC-3AM's EEPROM: its two calibration slots kept in a file per serial,
so a probe keeps what was written to it across runs and processes, as a real one does."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from rig.errors import BadInput
from rig.probe.block import BLOCK_SIZE, MAX_BLOCK_SIZE, block_size


class Eeprom:
    """Two slots of 424 bytes (the largest block) in a file, erased bytes 0xFF; a file of
    two 120-byte slots (before layout 2) is read as such. Every write replaces the file
    atomically, so the simulator never leaves a file that a real EEPROM could not."""

    SLOT = MAX_BLOCK_SIZE
    SIZE = 2 * SLOT
    LEGACY_SIZE = 2 * BLOCK_SIZE

    def __init__(self, path: Path) -> None:
        self.path = path
        try:
            image = path.read_bytes()
        except FileNotFoundError:
            image = b"\xff" * self.SIZE
        except OSError as exc:
            raise BadInput(f"simulated probe EEPROM {path}: cannot read ({exc.strerror})") from exc
        if len(image) == self.LEGACY_SIZE:
            pad = b"\xff" * (self.SLOT - BLOCK_SIZE)
            image = image[:BLOCK_SIZE] + pad + image[BLOCK_SIZE:] + pad
        if len(image) != self.SIZE:
            raise BadInput(
                f"simulated probe EEPROM {path}: {len(image)} bytes, expected {self.SIZE}"
            )
        self._image = bytearray(image)

    def slot(self, slot: int) -> bytes:
        """The slot's block: as many bytes as its header says (120 when it says nothing)."""
        start = (slot - 1) * self.SLOT
        region = bytes(self._image[start : start + self.SLOT])
        return region[: block_size(region)]

    def write(self, slot: int, data: bytes, torn_after: int | None = None) -> None:
        """Write a slot; with ``torn_after`` only that many bytes make it (power loss)."""
        start = (slot - 1) * self.SLOT
        n = len(data) if torn_after is None else torn_after
        self._image[start : start + n] = data[:n]
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=self.path.name, suffix=".tmp", dir=self.path.parent)
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(self._image)
            os.replace(tmp, self.path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
