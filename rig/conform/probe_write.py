"""The probe clauses that write (P5 …): on the simulator, or on hardware with
``--allow-write``; each leaves the probe with the calibration it had."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from calib.frames import Pose
from calib.model import ProbeCoefficients, ReferenceField, SensorCalibration
from rig.conform.kit import ClauseFailed, Skip, guarded, require
from rig.devices import Probe, SampleBlock, WriteBackError

LEVEL = Pose(0.0, 0.0, 0.0)


def mean_of(probe: Probe, n: int = 40) -> tuple[np.ndarray, np.ndarray, SampleBlock]:
    block = guarded(lambda: probe.capture(n), f"capture({n})")
    require(len(block) > 0, f"capture({n}) gave no samples")
    return block.acc.mean(axis=0), block.mag.mean(axis=0), block


def kit_coefficients(identity: Any, acc: np.ndarray, mag: np.ndarray, serial: str,
                  field_ut: float = 50.0) -> ProbeCoefficients:
    """Coefficients that make the mean raw ``acc`` 1 g and ``mag`` ``field_ut`` long:
    diagonal, no bias (valid for any probe, calibrating nothing)."""
    acc_scale = 1.0 / max(float(np.linalg.norm(acc)), 1e-9)
    mag_scale = field_ut / max(float(np.linalg.norm(mag)), 1e-9)
    return ProbeCoefficients(
        accelerometer=SensorCalibration(np.eye(3) * acc_scale, np.zeros(3), "g"),
        magnetometer=SensorCalibration(np.eye(3) * mag_scale, np.zeros(3), "uT"),
        reference=ReferenceField(math.nan, None),
        method="conformance kit",
        serial=serial,
    )


def write_back(probe: Probe, bench: Any, state: dict[str, Any],
                hold: Callable[[Pose], None], allow_write: bool) -> str:
    if bench is None and not allow_write:
        raise Skip("read-only on hardware (--allow-write writes a calibration)")
    identity = state.get("identity") or guarded(probe.identify, "identify()")
    hold(LEVEL)
    acc, mag, _ = mean_of(probe)
    new = kit_coefficients(identity, acc, mag, identity.serial)
    report = guarded(lambda: probe.write_calibration(new), "write_calibration()")
    active = guarded(probe.read_active_calibration, "read_active_calibration()")
    require((active.slot, active.crc) == (report.slot, report.crc),
             f"after the write the active slot is {active.slot} CRC 0x{active.crc:08X}, the "
             f"report said {report.slot} CRC 0x{report.crc:08X}")
    require(active.coefficients is not None, "the written calibration does not read back")
    got = active.coefficients.accelerometer.matrix
    require(np.allclose(got, new.accelerometer.matrix, rtol=1e-6, atol=1e-9),
             f"the accelerometer matrix reads back {got.tolist()}, wrote "
             f"{new.accelerometer.matrix.tolist()}")
    evidence = [f"wrote slot {probe.capabilities.slot_name(report.slot)} "
                f"CRC 0x{report.crc:08X}, read back equal and active"]
    fail = getattr(bench.probe, "fail_writes", None) if bench is not None else None
    if fail is None:
        return "; ".join([*evidence, "(no simulator: the rollback not tried)"])
    worse = kit_coefficients(identity, acc * 1.01, mag, identity.serial)
    fail(True)
    try:
        guarded(lambda: probe.write_calibration(worse), "write_calibration()")
    except WriteBackError as exc:
        rollback = exc.rollback
        require(rollback is not None and rollback.ok,
                 f"the failed write was not rolled back and confirmed: {exc}")
        evidence.append(f"a write that fails its check: WriteBackError at '{exc.step}', "
                        f"{rollback.action}")
    except Exception as exc:
        raise ClauseFailed(f"a write that fails its check raised {type(exc).__name__} ({exc}), "
                           "not WriteBackError") from None
    else:
        raise ClauseFailed("a write that fails its check was reported as written")
    finally:
        fail(False)
    after = guarded(probe.read_active_calibration, "read_active_calibration()")
    require((after.slot, after.crc) == (report.slot, report.crc),
             f"after the rollback the active slot is {after.slot} CRC 0x{after.crc:08X}, "
             f"not the previous {report.slot} CRC 0x{report.crc:08X}")
    return "; ".join([*evidence, "the previous calibration is active again"])


