"""Write: put verified coefficients into the probe through its driver, which stores them
(e.g. in an inactive EEPROM slot), reads them back byte for byte, activates and confirms
them and takes one sanity reading (``rig.devices.Probe.write_calibration``).
Refused unless these very
coefficients passed verification in this run or the run they came from, and unless they
were fitted for the probe in the fixture.

|G| with the new coefficients is measured before anything is written (the probe's own
samples, calibrated on the host), so a unit that fails it keeps its memory untouched. Any
failure of the write-back itself is rolled back by the driver (the previous calibration
active, also after a power-up) and the record says what was put back.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import numpy as np

from procedures.verify import coefficients_digest, run_coefficients
from rig.devices import Rollback, WriteBackError
from rig.errors import BadInput
from rig.interrupts import critical
from rig.runner import Context, Limit

# The sanity reading before the write: the mean of SANITY_SAMPLES samples at rest,
# calibrated with the new coefficients, |G| within 1 % of 1 g.
SANITY_GRAVITY_G = 0.01
SANITY_SAMPLES = 20


def _passed_verification(ctx: Context, digest: str) -> tuple[str, Mapping[str, Any]] | None:
    for record, _ in ctx.lineage():
        for step in reversed(record.get("steps", [])):
            data = step.get("data") or {}
            if (
                step["name"] == "verify"
                and step["status"] == "pass"
                and data.get("coefficients_sha256") == digest
            ):
                return record["run_id"], step
    return None


def write(ctx: Context) -> None:
    probe = ctx.need_probe()
    coefficients = run_coefficients(ctx)
    with ctx.step("write") as step:
        verified = _passed_verification(ctx, coefficients_digest(coefficients))
        if verified is None:
            raise BadInput(
                "these coefficients have not passed verification (in this run or the runs "
                "it came from): nothing was written to the probe"
            )
        serial = ctx.identity.serial if ctx.identity else None
        if coefficients.serial is not None and coefficients.serial != serial:
            raise BadInput(
                f"the coefficients were fitted for {coefficients.serial}, the probe in the "
                f"fixture is {serial}: nothing was written"
            )
        step.record["data"]["verified_in_run"] = verified[0]
        at_rest = probe.capture(SANITY_SAMPLES)
        gravity = float(np.linalg.norm(coefficients.accelerometer.apply(at_rest.acc.mean(axis=0))))
        if not step.measure(
            "check_gravity_g", gravity, "g", Limit(1 - SANITY_GRAVITY_G, 1 + SANITY_GRAVITY_G)
        ):
            ctx.emit("message", text="|G| with the new coefficients is off: nothing was written")
            return
        ctx.check_cancel()  # an abort asked meanwhile: nothing is written
        # an interrupt waits until the probe and the record agree on what was written
        with critical("writing the calibration into the probe"):
            # on disk before the EEPROM changes: a record left by a killed run says so
            data = step.record["data"]
            data["eeprom"] = "writing"
            ctx.files.save()
            try:
                report = probe.write_calibration(coefficients)
            except WriteBackError as exc:
                data["eeprom"] = _after_failure(exc.rollback)
                if exc.rollback is not None:
                    data["rollback"] = _rollback(exc.rollback)
                raise
            except Exception:
                # refused before the first write (the probe's serial, the block): untouched
                data["eeprom"] = "untouched"
                raise
            data["eeprom"] = "written"
            step.record["data"].update(
                {k: v for k, v in dataclasses.asdict(report).items() if not k.endswith("crc")},
                crc=f"0x{report.crc:08X}",
                previous_crc=f"0x{report.previous_crc:08X}",
            )
            ctx.files.record["summary"].update(
                coefficients_written=True, coefficients_crc=report.crc
            )
        slot = probe.capabilities.slot_name(report.slot)
        ctx.emit("message", text=f"written to the probe, slot {slot} (sequence {report.sequence}), "
                 f"read back byte for byte, active; CRC 0x{report.crc:08X}")


def _after_failure(rollback: Rollback | None) -> str:
    """What a failed write-back left in the EEPROM, from the driver's own account."""
    if rollback is None:
        return "untouched"  # it failed before anything could change
    if not rollback.ok:
        return "unknown"
    return "restored" if rollback.changed else "untouched"


def _rollback(rollback: Rollback) -> dict[str, object]:
    doc = dataclasses.asdict(rollback)
    if rollback.active_crc is not None:
        doc["active_crc"] = f"0x{rollback.active_crc:08X}"
    return doc
