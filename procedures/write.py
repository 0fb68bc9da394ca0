"""Write: put verified coefficients into the probe through its driver, which stores them
(e.g. in an inactive EEPROM slot), reads them back byte for byte, activates and confirms
them and takes one sanity reading (``rig.devices.Probe.write_calibration``).
Refused unless these very
coefficients passed verification in this run or the run they came from, and unless they
were fitted for the probe in the fixture — whose serial is read again right before.

|G| with the new coefficients is measured before anything is written (the probe's own
samples, calibrated on the host), so a unit that fails it keeps its memory untouched. Any
failure of the write-back itself is rolled back by the driver (the previous calibration
active, also after a power-up); what the probe holds then is read over a fresh connection
(the record says so, not the driver's account).

Then the as-left check, through the probe itself (``as_left``): the driver's report of its
own write is not taken for it. A probe that reports its calibrated output
(``capabilities.calibrated_output``) is asked where the stand stands — after an EOL's tour
its last pose, where the stand has been at rest since that pose's window: no move, no
settle — for ``AS_LEFT_SAMPLES`` samples: its output is judged against gravity, the
reference field and the stand's pose with the verification limits (and the window's
noise), and against the written coefficients applied to the same samples' raw counts. A
probe that cannot is reset (where it can) and its active calibration read again over a
fresh connection. A mismatch: the write is undone (``undo_write``), what the probe then
holds read over a fresh connection, and the unit FAILS — the probe does not apply what was
written. So does a unit whose driver's own sanity check after activation finds its
calibrated output contradicting the block (``CalibrationMisapplied``): rolled back by the
driver, it is the unit's fault (FAIL, set aside for rework), not the station's.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from calib import as_left as asl
from calib import qc
from calib.frames import Pose, wrap_deg
from calib.thermal_coefficients import ThermalCoefficients
from procedures.capture import (
    STAND_STILL_DEG,
    CaptureFailed,
    confirm_seated,
    ensure_homed,
    window_stillness,
)
from procedures.verify import coefficients_digest, run_coefficients
from rig.devices import (
    CalibratedBlock,
    CalibrationMisapplied,
    ProbeError,
    Rollback,
    SampleBlock,
    WriteBackError,
    WriteReport,
)
from rig.errors import BadInput, DeviceError
from rig.interrupts import critical
from rig.runner import Context, Limit, Step

# The sanity reading before the write: the mean of SANITY_SAMPLES samples at rest,
# calibrated with the new coefficients, |G| within 1 % of 1 g.
SANITY_GRAVITY_G = 0.01
SANITY_SAMPLES = 20
# The as-left check: the probe's own output for this many samples where the stand stands.
# The comparison with the written coefficients needs one; the window's stillness (its two
# halves) four; the judgement against the limits a mean whose noise allowance (calib.as_left)
# stays a fraction of the tightest limit: at 0.5 mg of noise INC's standard error over 10
# samples is some 0.005°, its allowance some 0.02° beside ±0.1°. At the probe's slowest
# rate (10 Hz: a probe that answers its raw and its calibrated output in one sample period), 1 s.
AS_LEFT_SAMPLES = 10
# A read-back within this of a pose of the tour is that pose (the stand's in-position
# window on the RS-3 is 10 mdeg; a move's repeatability, a few).
POSE_MATCH_DEG = 0.05
NOT_APPLIED = "the probe does not apply what was written"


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
    known = _tour_poses(ctx)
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
        same_probe(ctx)
        at_rest = probe.capture(SANITY_SAMPLES)
        gravity = float(np.linalg.norm(coefficients.accelerometer.apply(at_rest.acc.mean(axis=0))))
        if not step.measure(
            "check_gravity_g", gravity, "g", Limit(1 - SANITY_GRAVITY_G, 1 + SANITY_GRAVITY_G)
        ):
            ctx.emit("message", text="|G| with the new coefficients is off: nothing was written")
            return
        report = write_coefficients(ctx, step, coefficients)
        if report is None:
            return
        slot = probe.capabilities.slot_name(report.slot)
        ctx.emit("message", text=f"written to the probe, slot {slot} (sequence {report.sequence}), "
                 f"read back byte for byte, active; CRC 0x{report.crc:08X}")
        as_left(ctx, step, coefficients, report, known)


def _tour_poses(ctx: Context) -> list[tuple[str, Pose]]:
    """The poses of the station's calibration and validation sets, by id."""
    from procedures.capture import pose_sets
    from procedures.tour import CALIBRATION, VALIDATION

    return [pp for s in pose_sets(ctx, CALIBRATION, VALIDATION).values() for pp in s.poses]


def same_probe(ctx: Context) -> None:
    """The serial, read again right before the write, must be the identify step's."""
    expected = ctx.identity.serial if ctx.identity else None
    now = ctx.need_probe().identify().serial
    if expected is not None and now != expected:
        raise ProbeError(
            f"the probe's serial reads {now} now, {expected} at identify: another probe, or "
            "an identity that cannot be trusted; nothing was written"
        )


def write_coefficients(
    ctx: Context, step: Step, coefficients: Any, **record: Any
) -> WriteReport | None:
    """``write_calibration`` inside a section an interrupt cannot cut, with the record of
    what the probe holds kept true (``data.eeprom``) at every moment; ``record``: more of
    the write's data. None: the probe misapplied the block (its own output contradicts
    it), the step failed and the driver rolled the write back."""
    probe = ctx.need_probe()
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
            _confirm(ctx, data, _previous(_as_found_crc(ctx), exc.rollback, None),
                     "the failed write")
            if isinstance(exc.__cause__, CalibrationMisapplied):  # the unit's fault
                step.fail(f"{NOT_APPLIED}: {exc.problem}"
                          + (f"; {exc.rollback.action}" if exc.rollback else ""))
                ctx.emit("message", text=f"{NOT_APPLIED}: the write was rolled back")
                return None
            raise
        except Exception:
            # refused before the first write (the probe's serial, the block): untouched
            data["eeprom"] = "untouched"
            raise
        data["eeprom"] = "written"
        data.update(
            {k: v for k, v in dataclasses.asdict(report).items() if not k.endswith("crc")},
            crc=f"0x{report.crc:08X}",
            previous_crc=f"0x{report.previous_crc:08X}",
            **record,
        )
        ctx.files.record["summary"].update(
            coefficients_written=True, coefficients_crc=report.crc
        )
    return report


def _as_found_crc(ctx: Context) -> int | None:
    found = ctx.results.get("as_found")
    return None if found is None else found.crc


def _previous(crc: int | None, rollback: Rollback | None, written: int | None) -> set[int]:
    """The CRCs that are the probe's previous calibration: its own, and when it had none,
    the block its driver's rollback says stands for none (a probe that cannot go back to
    none gets its nominal block) — never the written one."""
    want = set() if crc is None else {crc}
    if crc == 0 and rollback is not None and rollback.active_crc not in (None, 0, written):
        want.add(rollback.active_crc)
    return want


def _confirm(ctx: Context, data: dict[str, Any], want: set[int], what: str) -> bool:
    """Read what the probe holds over a fresh connection (the driver's state gone) and
    set ``data.eeprom`` by it: "restored" only if it is the previous calibration (a CRC
    of ``want``). Returns whether it was."""
    probe = ctx.need_probe()
    try:
        if hasattr(probe, "reconnect"):  # the station's boundary (rig.boundary)
            probe.reconnect()
        active = probe.read_active_calibration()
    except DeviceError as exc:
        data["eeprom"] = "unknown"
        data["eeprom_check"] = f"after {what}, the probe could not be read: {exc}"
        return False
    held = f"0x{active.crc:08X}" if active.slot else "no calibration"
    if active.crc in want:
        data["eeprom_check"] = (f"after {what}, read over a fresh connection: the previous "
                                f"calibration ({held}) is active")
        if data.get("eeprom") == "unknown":
            data["eeprom"] = "restored"
        return True
    wanted = " or ".join(f"0x{c:08X}" for c in sorted(want)) or "unknown"
    data["eeprom"] = "unknown"
    data["eeprom_check"] = (f"after {what}, read over a fresh connection: the probe holds "
                            f"{held}, not the previous calibration ({wanted})")
    return False


# ---------------------------------------------------------------- as left


def as_left(
    ctx: Context, step: Step, coefficients: Any, report: WriteReport,
    known: Sequence[tuple[str, Pose]],
) -> bool:
    """The as-left check of the write ``report`` (see the module): recorded as the write
    step's ``as_left``; a mismatch undoes the write and fails the step. ``known``: poses by
    id, to name where the stand stands. Returns whether the probe applies what was
    written."""
    probe = ctx.need_probe()
    data = step.record["data"]
    active = probe.read_active_calibration()
    problems = []
    if (active.slot, active.crc) != (report.slot, report.crc):
        problems.append(
            f"{NOT_APPLIED}: its active calibration is slot {active.slot} CRC "
            f"0x{active.crc:08X}, not the written slot {report.slot} CRC 0x{report.crc:08X}"
        )
        data["as_left"] = {"evidence": "the active calibration", "verdict": "fail",
                           "failures": list(problems)}
    elif probe.capabilities.calibrated_output:
        try:
            result = _own_output(ctx, step, coefficients, known)
        except _NoOutput as exc:  # no calibration active, or none that it applies
            problems = _stored_block(ctx, coefficients, report, data, str(exc))
        else:
            data["as_left"] = {"evidence": "the probe's own calibrated output",
                               **result.to_dict()}
            if result.failures:
                head = NOT_APPLIED if not result.applies else (
                    "the probe's own output after the write is outside the limits")
                problems.append(f"{head}: {result.failures[0]}")
                problems.extend(result.failures[1:])
    else:
        problems = _stored_block(ctx, coefficients, report, data)
    ctx.files.record["summary"]["as_left"] = data["as_left"]["verdict"]
    if not problems:
        ctx.emit("message", text=f"as left: {data['as_left']['evidence']} agrees with what "
                 "was written")
        return True
    for problem in problems:
        step.fail(problem)
    ctx.emit("message", text=f"as left: {problems[0]}; putting the previous calibration back")
    _undo(ctx, data, report)
    return False


def _own_output(
    ctx: Context, step: Step, coefficients: Any, known: Sequence[tuple[str, Pose]]
) -> asl.AsLeft:
    """Ask the probe for its own output where the stand stands (named by the pose of
    ``known`` it is at), the window still in itself and the stand not moved during it;
    retried as a capture is."""
    probe, stand = ctx.need_probe(), ctx.need_stand()
    confirm_seated(ctx)
    ensure_homed(ctx)
    retries = ctx.config.capture.retries_per_pose
    problems: list[str] = []
    with ctx.time_as("as_left"):
        for attempt in range(retries + 1):
            ctx.check_cancel()
            before = stand.read_pose()
            try:
                block = probe.calibrated_output(AS_LEFT_SAMPLES)
            except ProbeError as exc:
                raise _NoOutput(f"its own output could not be read: {exc}") from exc
            after = stand.read_pose()
            pid = _pose_id(known, after)
            problems = _unsteady(block, before, after)
            if not problems:
                break
            step.record["data"].setdefault("retries", []).append(
                {"pose": pid, "attempt": attempt + 1, "problems": problems, "as_left": True})
            ctx.emit("message", text=f"as left at {pid}: {'; '.join(problems)}; retrying")
        else:
            raise CaptureFailed(f"the as-left window at {pid}: {'; '.join(problems)} — still "
                                f"after {retries + 1} attempts")
    limits = qc.Limits(**dataclasses.asdict(ctx.config.limits))
    return asl.judge(
        coefficients, [pid], [_angles(after)], [block.gravity_g], [block.field_ut],
        [block.acc], [block.mag], [block.temperature_c], limits,
    )


def _pose_id(known: Sequence[tuple[str, Pose]], at: Pose) -> str:
    """The id of the pose of ``known`` the stand is at, else its angles."""
    for pid, pose in known:
        if max(abs(wrap_deg(pose.azimuth_deg - at.azimuth_deg)),
               abs(pose.inclination_deg - at.inclination_deg),
               abs(wrap_deg(pose.toolface_deg - at.toolface_deg))) <= POSE_MATCH_DEG:
            return pid
    return f"AZ {at.azimuth_deg:.2f}° INC {at.inclination_deg:.2f}° TF {at.toolface_deg:.2f}°"


def _unsteady(block: CalibratedBlock, before: Pose, after: Pose) -> list[str]:
    """What makes an as-left window unfit to judge against the stand's pose (empty: fit)."""
    raw = SampleBlock(counter=block.counter, acc=block.acc, mag=block.mag,
                      temperature_c=block.temperature_c,
                      host_time_s=np.zeros(len(block)), dropped=0)
    problems = []
    window = window_stillness(raw)
    if not window.still:
        problems.append(window.moved())
    moved = max(abs(wrap_deg(after.azimuth_deg - before.azimuth_deg)),
                abs(after.inclination_deg - before.inclination_deg),
                abs(wrap_deg(after.toolface_deg - before.toolface_deg)))
    if moved > STAND_STILL_DEG:
        problems.append(f"the stand moved {moved:.3f}° during the window")
    return problems


class _NoOutput(Exception):
    """The probe did not give its calibrated output (it says so: no calibration active)."""


def _angles(pose: Pose) -> list[float]:
    return [pose.azimuth_deg, pose.inclination_deg, pose.toolface_deg]


def _stored_block(
    ctx: Context, coefficients: Any, report: WriteReport, data: dict[str, Any], why: str = ""
) -> list[str]:
    """A probe that cannot report its calibrated output (``why``: one that could not
    now): reset it (where it can) and read its active calibration over a fresh
    connection; it must be what was written."""
    probe = ctx.need_probe()
    how = "a fresh connection"
    if probe.capabilities.reset:
        probe.reset()
        how = "a reset and a fresh connection"
    if hasattr(probe, "reconnect"):
        probe.reconnect()
    else:
        how = "the same connection (the probe is not behind the station's boundary)"
    active = probe.read_active_calibration()
    problems = []
    if (active.slot, active.crc) != (report.slot, report.crc):
        problems.append(f"{NOT_APPLIED}: after {how} its active calibration is slot "
                        f"{active.slot} CRC 0x{active.crc:08X}, not the written CRC "
                        f"0x{report.crc:08X}")
    elif not _same_numbers(coefficients, active):
        problems.append(f"{NOT_APPLIED}: after {how} its active calibration reads back "
                        "other numbers than were written")
    data["as_left"] = {
        "evidence": f"the active calibration re-read over {how}"
        + (f" ({why})" if why else ""),
        "verdict": "fail" if problems else "pass", "slot": active.slot,
        "crc": f"0x{active.crc:08X}", "failures": list(problems),
    }
    return problems


def _same_numbers(coefficients: Any, active: Any) -> bool:
    """The written numbers and those read back, to the precision a block stores."""
    if isinstance(coefficients, ThermalCoefficients):
        got = getattr(active, "thermal", None)
        return got is not None and got.terms.shape == coefficients.terms.shape and bool(
            np.allclose(got.terms, coefficients.terms, rtol=1e-5, atol=1e-9))
    got = active.coefficients
    if got is None:
        return False
    pairs = ((got.accelerometer, coefficients.accelerometer),
             (got.magnetometer, coefficients.magnetometer))
    return all(np.allclose(a.matrix, b.matrix, rtol=1e-5, atol=1e-9)
               and np.allclose(a.bias, b.bias, rtol=1e-5, atol=1e-6) for a, b in pairs)


def _undo(ctx: Context, data: dict[str, Any], report: WriteReport) -> None:
    """Put the previous calibration back (the driver's ``undo_write``) and record what the
    probe holds then, read over a fresh connection: "restored" or "unknown"."""
    probe = ctx.need_probe()
    summary = ctx.files.record["summary"]
    with critical("putting the previous calibration back into the probe"):
        data["eeprom"] = "unknown"  # until the station has read what it holds
        summary.update(coefficients_written=False, coefficients_crc=None)
        ctx.files.save()
        rollback = None
        try:
            rollback = probe.undo_write(report)
        except DeviceError as exc:
            data["rollback"] = {"ok": False, "changed": True, "action": f"undo failed: {exc}"}
        else:
            data["rollback"] = _rollback(rollback)
        previous = report.previous_crc if report.previous_slot else 0
        _confirm(ctx, data, _previous(previous, rollback, report.crc), "the undone write")
        ctx.files.save()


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
