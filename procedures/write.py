"""Write: put verified coefficients into the probe's EEPROM (inactive slot, read back byte
for byte, activate, confirm the CRC, one sanity reading). Refused unless these very
coefficients passed verification in this run or the run they came from, and unless they
were fitted for the probe in the fixture."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import numpy as np

from procedures.verify import coefficients_digest, run_coefficients
from rig.errors import BadInput
from rig.interrupts import critical
from rig.probe.od import SLOT_NAMES
from rig.runner import Context, Limit

# The sanity reading is one sample at rest: |G| within 1 % of 1 g (its noise is 0.05 %).
SANITY_GRAVITY_G = 0.01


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
        # an interrupt waits until the probe and the record agree on what was written
        with critical("writing the calibration into the probe's EEPROM"):
            report = probe.write_calibration(coefficients)
            step.record["data"].update(
                {k: v for k, v in dataclasses.asdict(report).items() if not k.endswith("crc")},
                crc=f"0x{report.crc:08X}",
                previous_crc=f"0x{report.previous_crc:08X}",
            )
            ctx.files.record["summary"].update(
                coefficients_written=True, coefficients_crc=report.crc
            )
        slot = SLOT_NAMES.get(report.slot, report.slot)
        ctx.emit("message", text=f"written to EEPROM slot {slot} (sequence {report.sequence}), "
                 f"read back byte for byte, active; CRC 0x{report.crc:08X}")
        gravity = float(np.linalg.norm(report.check_gravity_g))
        step.measure(
            "check_gravity_g", gravity, "g", Limit(1 - SANITY_GRAVITY_G, 1 + SANITY_GRAVITY_G)
        )
