"""The probe clauses that write (P5, P10, P11): on the simulator, or on hardware with
``--allow-write``; each leaves the probe with the calibration it had (``undo_write``)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from calib.frames import Pose
from calib.model import ProbeCoefficients, ReferenceField, SensorCalibration
from calib.thermal_coefficients import ThermalCoefficients
from rig.conform.dut import ProbeUnderTest
from rig.conform.kit import ClauseFailed, Skip, guarded, require
from rig.devices import (
    LAYOUT_CONSTANT,
    LAYOUT_TEMPERATURE_POLYNOMIAL,
    Probe,
    SampleBlock,
    WriteBackError,
    WriteReport,
)

LEVEL = Pose(0.0, 0.0, 0.0)
# P10: at these poses the probe's own output with the kit's calibration (the level pose's
# mean raw made 1 g and the site's field long): level, and on its side
OUTPUT_POSES = (LEVEL, Pose(0.0, 90.0, 0.0))
OUTPUT_SAMPLES = 10
# … the probe's output against the kit's coefficients on the same samples' raw counts
AGREE_GRAVITY_G = 1e-3
AGREE_FIELD_FRACTION = 1e-3
# … and against physics: the kit's diagonal calibration leaves the sensors' own errors
# (±5 % scale, ±3° misalignment, a bias of ±5 % of full scale), no unit's factor
OUTPUT_GRAVITY_G = 0.35
OUTPUT_FIELD_FRACTION = 0.30
# P11: a layout-2 block's temperature terms, small and known (per °C of the scale)
TEMPERATURE_TERM = 1e-4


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


def _may_write(dut: ProbeUnderTest) -> None:
    if dut.bench is None and not dut.allow_write:
        raise Skip("read-only on hardware (--allow-write writes a calibration)")


def _write(dut: ProbeUnderTest, coefficients: Any) -> WriteReport:
    return guarded(lambda: dut.probe.write_calibration(coefficients), "write_calibration()")


def _active(dut: ProbeUnderTest) -> Any:
    return guarded(dut.probe.read_active_calibration, "read_active_calibration()")


def _undo(dut: ProbeUnderTest, report: WriteReport, before: Any) -> str:
    """``undo_write(report)``: the calibration before it active again, confirmed."""
    try:
        rollback = guarded(lambda: dut.probe.undo_write(report), "undo_write()")
    except ClauseFailed:
        raise
    except Exception as exc:
        raise ClauseFailed(f"undo_write() raised {type(exc).__name__}: {exc}") from None
    after = _active(dut)
    stand_in = before.slot == 0 and after.crc == rollback.active_crc != report.crc
    require(rollback.ok and (after.crc == before.crc or stand_in),
            f"undo_write() of CRC 0x{report.crc:08X}: {rollback.action}; the active "
            f"calibration is CRC 0x{after.crc:08X}, not the previous 0x{before.crc:08X}")
    return f"undone: {rollback.action}"


def write_back(dut: ProbeUnderTest) -> str:
    _may_write(dut)
    probe, bench = dut.probe, dut.bench
    identity = dut.identify()
    original = _active(dut)
    dut.hold(LEVEL)
    acc, mag, _ = mean_of(probe)
    new = kit_coefficients(identity, acc, mag, identity.serial)
    report = _write(dut, new)
    _read_back(dut, report, new, "after the write")
    dut.reopen()  # a fresh connection: what the probe holds, not what its driver remembers
    _read_back(dut, report, new, "over a fresh connection")
    evidence = [f"wrote slot {dut.probe.capabilities.slot_name(report.slot)} "
                f"CRC 0x{report.crc:08X}, read back equal and active, also over a fresh "
                "connection"]
    fail = getattr(bench.probe, "fail_writes", None) if bench is not None else None
    if fail is None:
        evidence.append("(no simulator: the rollback not tried)")
    else:
        evidence.append(_rolls_back(dut, report, identity, acc, mag, fail))
    evidence.append(_undo(dut, report, original))
    return "; ".join(evidence)


def _read_back(dut: ProbeUnderTest, report: WriteReport, new: ProbeCoefficients,
               when: str) -> None:
    active = _active(dut)
    require((active.slot, active.crc) == (report.slot, report.crc),
            f"{when} the active slot is {active.slot} CRC 0x{active.crc:08X}, the report "
            f"said {report.slot} CRC 0x{report.crc:08X}")
    require(active.coefficients is not None, f"{when} the written calibration does not "
            "read back")
    got = active.coefficients.accelerometer.matrix
    require(np.allclose(got, new.accelerometer.matrix, rtol=1e-6, atol=1e-9),
            f"{when} the accelerometer matrix reads back {got.tolist()}, wrote "
            f"{new.accelerometer.matrix.tolist()}")


def _rolls_back(dut: ProbeUnderTest, report: WriteReport, identity: Any, acc: np.ndarray,
                mag: np.ndarray, fail: Any) -> str:
    worse = kit_coefficients(identity, acc * 1.01, mag, identity.serial)
    fail(True)
    try:
        _write(dut, worse)
    except WriteBackError as exc:
        rollback = exc.rollback
        require(rollback is not None and rollback.ok,
                f"the failed write was not rolled back and confirmed: {exc}")
        said = f"a write that fails its check: WriteBackError at '{exc.step}', {rollback.action}"
    except Exception as exc:
        raise ClauseFailed(f"a write that fails its check raised {type(exc).__name__} ({exc}), "
                           "not WriteBackError") from None
    else:
        raise ClauseFailed("a write that fails its check was reported as written")
    finally:
        fail(False)
    after = _active(dut)
    require((after.slot, after.crc) == (report.slot, report.crc),
            f"after the rollback the active slot is {after.slot} CRC 0x{after.crc:08X}, "
            f"not the previous {report.slot} CRC 0x{report.crc:08X}")
    return f"{said}; the previous calibration is active again"


def applies(dut: ProbeUnderTest) -> str:
    """The kit's calibration, made from the driver's counts, written; the probe's own
    output must be what it gives for the same samples' counts, and physical."""
    _may_write(dut)
    probe = dut.probe
    if not probe.capabilities.calibrated_output:
        raise Skip("the probe reports no calibrated output (capabilities.calibrated_output): "
                   "the station re-reads its block over a fresh connection after a write")
    identity = dut.identify()
    field_ut = dut.field_ut()
    original = _active(dut)
    dut.hold(LEVEL)
    acc, mag, _ = mean_of(probe)
    kit = kit_coefficients(identity, acc, mag, identity.serial, field_ut)
    report = _write(dut, kit)
    try:
        evidence = [_output_at(dut, pose, kit, field_ut) for pose in OUTPUT_POSES]
    finally:
        undone = _undo(dut, report, original)
    return "; ".join([*evidence, undone])


def _output_at(dut: ProbeUnderTest, pose: Pose, kit: ProbeCoefficients, field_ut: float) -> str:
    from calib import frames

    dut.hold(pose)
    out = guarded(lambda: dut.probe.calibrated_output(OUTPUT_SAMPLES),
                  f"calibrated_output({OUTPUT_SAMPLES})")
    host_g, host_b = kit.accelerometer.apply(out.acc), kit.magnetometer.apply(out.mag)
    off_g = float(np.max(np.abs(out.gravity_g - host_g)))
    off_b = float(np.max(np.abs(out.field_ut - host_b))) / field_ut
    g, b = out.gravity_g.mean(axis=0), out.field_ut.mean(axis=0)
    require(off_g <= AGREE_GRAVITY_G and off_b <= AGREE_FIELD_FRACTION,
            f"at {pose} the probe's own output is {np.round(g, 3).tolist()} g, "
            f"|B| {np.linalg.norm(b):.3g} µT; the calibration written gives "
            f"{np.round(host_g.mean(axis=0), 3).tolist()} g, "
            f"|B| {np.linalg.norm(host_b.mean(axis=0)):.3g} µT for the driver's counts of the "
            "same samples: the probe applies its calibration to other counts than the driver "
            "reports (a unit or a scale the driver adds, its sensitivity to match?)")
    expected = frames.rotation_matrix(pose.azimuth_deg, pose.inclination_deg,
                                      pose.toolface_deg)[2, :]
    require(float(np.max(np.abs(g - expected))) <= OUTPUT_GRAVITY_G
            and abs(float(np.linalg.norm(b)) / field_ut - 1) <= OUTPUT_FIELD_FRACTION,
            f"at {pose} the probe's own output is {np.round(g, 3).tolist()} g (expected "
            f"about {np.round(expected, 3).tolist()}), |B| {np.linalg.norm(b):.3g} µT "
            f"(the field is {field_ut:.3g} µT): the sensitivities are not the device's")
    return (f"at {pose}: the probe's own output {np.round(g, 3).tolist()} g, "
            f"|B| {np.linalg.norm(b):.1f} µT of {field_ut:.1f}, within {off_g:.1g} g of the "
            "calibration on the same samples")


def layouts(dut: ProbeUnderTest) -> str:
    """Each layout the probe claims and accepts, written and read back as that layout."""
    _may_write(dut)
    probe = dut.probe
    identity = dut.identify()
    original = _active(dut)
    acc, mag, _ = mean_of(probe)
    kit = kit_coefficients(identity, acc, mag, identity.serial)
    evidence = []
    for layout in probe.capabilities.layouts:
        if not guarded(lambda layout=layout: probe.accepts_layout(layout), "accepts_layout()"):
            evidence.append(f"{layout}: not accepted by this probe, not tried")
            continue
        coefficients = kit if layout == LAYOUT_CONSTANT else _thermal(kit)
        report = _write(dut, coefficients)
        try:
            active = _active(dut)
            thermal = getattr(active, "thermal", None)
            if layout == LAYOUT_TEMPERATURE_POLYNOMIAL:
                require(thermal is not None and thermal.terms.shape == coefficients.terms.shape
                        and np.allclose(thermal.terms, coefficients.terms, rtol=1e-5,
                                        atol=1e-12),
                        f"a {layout} block written (order {coefficients.order}) reads back as "
                        f"{'a constant one' if thermal is None else f'order {thermal.order}'}: "
                        "the probe does not store the layout it claims")
            else:
                require(thermal is None and active.coefficients is not None,
                        f"a {layout} block reads back as another layout")
        finally:
            _undo(dut, report, original)
        evidence.append(f"{layout}: written (CRC 0x{report.crc:08X}) and read back as written")
    return "; ".join(evidence) + "; each undone"


def _thermal(kit: ProbeCoefficients) -> ThermalCoefficients:
    """The kit's coefficients as a layout-2 block of order 1 with small, known terms."""
    c0 = np.concatenate([kit.accelerometer.matrix.ravel(), kit.accelerometer.bias,
                         kit.magnetometer.matrix.ravel(), kit.magnetometer.bias])
    return ThermalCoefficients(np.vstack([c0, c0 * TEMPERATURE_TERM]), 25.0, -20.0, 85.0,
                               kit.reference, "conformance kit", kit.serial)
