"""Why a run did not pass, in one sentence an operator acts on, and what to do with the unit.

Built from the plain run record only, so the terminal, the operator page, `rig runs`, the
report, ``--json`` and the API all say the same words (the runner stores the sentence in
``summary.reason``). A limits failure names the quantity, the value, the pose and the
limit ("azimuth error 0.21° at pose V07 exceeds ±0.15°"), never a code name; an error or
an abort is its message, which the station's errors already write for people.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from calib.errors import CAUSES
from calib.quantities import ANGLES, QUANTITIES

_QUANTITY_WORDS = tuple((q.key, q.label) for q in QUANTITIES)

# measurement names → what a person calls them
MEASUREMENT_WORDS = {
    **{q.max_key: f"max {q.name} error" for q in QUANTITIES},
    "check_gravity_g": "|G| read after the write",
    "poses_captured": "poses captured",
    **{f"fit_{q.rms_key}": f"fit residual {q.label} (rms)" for q in ANGLES},
    "dip_deg": "dip",
    "reduced_chi2_accelerometer": "reduced χ² acc.",
    "reduced_chi2_magnetometer": "reduced χ² mag.",
    "condition_number": "fit condition number",
    # the verification's uncertainty (procedures/verify.py)
    **{f"max_{q}_u": f"largest expanded uncertainty U (k = 2) of the {w} error"
       for q, w in _QUANTITY_WORDS},
    **{f"max_{q}_err_plus_u": f"max {w} error + U (the guarded decision's measure)"
       for q, w in _QUANTITY_WORDS},
    **{f"p_exceed_{q}": f"chance the {w} error exceeds its limit somewhere"
       for q, w in _QUANTITY_WORDS},
    "max_u_over_limit": "largest U as a fraction of its limit",
    # the capture and the fit
    "calibration_poses_captured": "calibration poses captured",
    "validation_poses_captured": "validation poses captured",
    "kinematic_bound_s": "least stand time of the tour",
    "dip_se_deg": "dip's standard error",
    "total_field_from_nominal_ut": "total field from the nominal sensitivity",
    "stand_azimuth_zero_se_deg": "stand's azimuth zero, standard error",
    "stand_inclination_zero_se_deg": "stand's inclination zero, standard error",
    "consistency_chi2": "captures' consistency χ²",
    "consistency_dof": "captures' consistency degrees of freedom",
    "max_pose_sigma": "largest pose inconsistency (σ)",
    "poses_recaptured": "poses captured again",
    # the qualification (procedures/qualify.py)
    "seat_tilt_y_deg": "seat tilt about y",
    "seat_tilt_z_deg": "seat tilt about z",
    "seat_tilt_deg": "seat tilt",
    "seat_tilt_se_deg": "seat tilt's standard error",
    "turn_deg": "turn of the probe in its seat",
    "stand_azimuth_zero_deg": "stand's azimuth zero",
    "stand_inclination_zero_deg": "stand's inclination zero",
    "qualification_chi2": "qualification fit χ²",
    "stand_repeatability_azimuth_mdeg": "stand repeatability, azimuth",
    "stand_repeatability_inclination_mdeg": "stand repeatability, inclination",
    "stand_repeatability_toolface_mdeg": "stand repeatability, toolface",
    **{f"stand_repeatability_{a}_se_mdeg": f"stand repeatability, {a}: its standard uncertainty"
       for a in ("azimuth", "inclination", "toolface")},
    "toolface_zero_deg": "seat's toolface zero",
    **{f"drift_{q.max_key}": f"master's {q.label} error against its certificate"
       for q in ANGLES},
    "drift_acc_bias_mg": "master's accelerometer bias drift",
    "drift_acc_matrix_fraction": "master's accelerometer matrix drift",
    "drift_mag_matrix_fraction": "master's magnetometer matrix drift",
    "seat_field_nt": "magnetic field of the seat (a magnetised seat or clamp)",
    "seat_field_fraction": "magnetic field of the seat, as a fraction of the field",
    "stand_inclination_axis_tilt_deg": "stand's inclination axis off perpendicular",
    "stand_toolface_axis_tilt_deg": "stand's toolface axis off perpendicular",
    **{f"stand_encoder_scale_{a}_ppm": f"stand's {a} encoder scale error"
       for a in ("azimuth", "inclination", "toolface")},
    # the intermediate check (procedures/check.py): the station's terms now, and each
    # group's change since the qualification
    **{f"seat_field_{a}_nt": f"magnetic field of the seat, {a} (probe frame)" for a in "xyz"},
    "seat_field_change_nt": "change of the seat's magnetic field since the qualification",
    "seat_tilt_change_deg": "change of the seat's tilt since the qualification",
    "toolface_zero_change_deg": "change of the seat's toolface zero since the qualification",
    "stand_azimuth_zero_change_deg": "change of the stand's azimuth zero since the "
                                     "qualification",
    "stand_inclination_zero_change_deg": "change of the stand's inclination zero since the "
                                         "qualification",
    "stand_axis_tilt_change_deg": "change of the stand's axes' tilts since the qualification",
    "stand_encoder_scale_change_ppm": "change of the stand's encoder scales since the "
                                      "qualification",
    "seat_field_detectable_nt": "smallest seat field this check sees (99 %)",
    "check_chi2": "check fit χ² (the standard against its certificate)",
    "total_field_ut": "total field of the site",
    # the gauge study (procedures/gauge.py)
    **{f"grr_{q}_percent": f"%GRR of the {w} error" for q, w in _QUANTITY_WORDS},
    **{f"ndc_{q}": f"distinct categories of the {w} error (ndc)" for q, w in _QUANTITY_WORDS},
    **{f"repeatability_{q.record_key}": f"repeatability of the {q.label} error"
       for q in QUANTITIES},
    **{f"repeatability_{q.max_key}": f"repeatability of the largest {q.label} error"
       for q in QUANTITIES[:3]},  # the gauge study's maxima: INC, TF, AZ
}

UNIT_SYMBOLS = {"deg": "°", "g": " g", "poses": " poses", "uT": " µT", "": ""}
# the |B| measurements are fractions of the field whatever unit their record gives
FRACTION_NAMES = ("max_field_u", "max_field_err_plus_u")


def unit_of(m: Mapping[str, Any]) -> str:
    """The unit a measurement is shown in: a fraction of the field as such (older records
    give those no unit), a chance as a probability."""
    name = str(m.get("name", ""))
    if name.endswith("_fraction") or name in FRACTION_NAMES:
        return "fraction"
    if name.startswith("p_exceed_"):
        return "probability"
    return m.get("unit") or ""


def words(name: str) -> str:
    """A measurement's name as people say it (an unknown name is shown with spaces)."""
    return MEASUREMENT_WORDS.get(name, name.replace("_", " "))


def number(value: float | None, unit: str = "", digits: int = 3) -> str:
    """A value as people read it: ``digits`` significant digits, its unit; a fraction of
    the field as a percentage."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "—"
    if unit == "fraction":
        return f"{100 * value:.{digits}g} %"
    if unit == "probability" and isinstance(value, int | float):
        return "< 0.0001 %" if 0 <= value < 1e-6 else f"{100 * value:.{digits}g} %"
    if isinstance(value, bool) or not isinstance(value, int | float):
        return str(value)  # not a number: shown as it is
    if isinstance(value, int):
        return f"{value}{UNIT_SYMBOLS.get(unit, ' ' + unit)}"
    return f"{value:.{digits}g}{UNIT_SYMBOLS.get(unit, ' ' + unit)}"


def limit_text(low: float | None, high: float | None, unit: str = "") -> str:
    """"±0.1°", "≤ 0.005 g", "0.99 … 1.01 g"."""

    def fmt(v: float) -> str:
        if unit == "fraction":
            return f"{100 * v:g} %"
        return f"{v:g}{UNIT_SYMBOLS.get(unit, ' ' + unit)}"

    if low is not None and high is not None:
        if math.isclose(low, -high):
            return f"±{fmt(high)}"
        return f"{low:g} … {fmt(high)}"
    if high is not None:
        return f"≤ {fmt(high)}"
    if low is not None:
        return f"≥ {fmt(low)}"
    return ""


def _step(record: Mapping[str, Any], status: str) -> Mapping[str, Any] | None:
    return next((s for s in record.get("steps", []) if s.get("status") == status), None)


def pose_violations(data: Mapping[str, Any]) -> list[tuple[float, str]]:
    """The verify step's out-of-limit values, worst first (by how far past its limit):
    (|value| / limit, sentence)."""
    limits, poses = data.get("limits") or {}, data.get("poses")
    found: list[tuple[float, str]] = []
    if not isinstance(limits, Mapping) or not isinstance(poses, list):
        return found
    for pose in poses:
        for q in QUANTITIES:
            value, limit = pose.get(q.record_key), limits.get(q.limit_key)
            if value is None or limit is None or not math.isfinite(value) or abs(value) <= limit:
                continue
            if q.unit == "fraction":
                shown, bound = f"{100 * value:+.3g} %", f"±{100 * limit:g} %"
            else:
                shown, bound = f"{value:+.3g}{q.symbol}", f"±{limit:g}{q.symbol}"
            ratio = abs(value) / limit if limit > 0 else math.inf
            found.append(
                (ratio, f"{q.name} error {shown} at pose {pose.get('pose')} exceeds {bound}")
            )
    found.sort(key=lambda item: -item[0])
    return found


def _measurement_sentence(m: Mapping[str, Any]) -> str:
    unit = unit_of(m)
    what = words(m.get("name", ""))
    if m.get("value") is None:
        return f"{what} was not measured"
    bound = limit_text(m.get("low"), m.get("high"), unit)
    return f"{what} {number(m['value'], unit)} is outside {bound}"


def _and_more(sentence: str, more: int, what: str = "out of limits") -> str:
    if more <= 0:
        return sentence
    return f"{sentence} (and {more} more {what})"


def reason(record: Mapping[str, Any]) -> str | None:
    """One sentence: why this run did not pass; None for a pass (or a run in progress)."""
    status = record.get("status")
    error = record.get("error") or {}
    if status in ("error", "aborted", "interrupted"):
        message = error.get("message") or error.get("type") or status
        if record.get("traceback"):  # not one of the station's errors: a bug
            step = _step(record, "error")
            where = f" in step {step['name']}" if step else ""
            return f"internal error{where} ({error.get('type')}: {message}): tell the line engineer"
        return message
    if status != "fail":
        return None
    step = _step(record, "fail")
    if step is None:
        return "a limit was not met"
    data = step.get("data") or {}
    unjudged = data.get("too_uncertain_reasons") if data.get("verdict") == TOO_UNCERTAIN else None
    if unjudged:  # neither a pass nor a fail: U leaves the probe unjudged
        return _and_more(str(unjudged[0]), len(unjudged) - 1, "too uncertain")
    if isinstance(data.get("reason"), str):  # a step that says in one sentence why it failed
        return data["reason"]
    violations = pose_violations(data)
    missed = [m for m in step.get("measurements") or [] if m.get("outcome") == "fail"]
    if violations:
        return _and_more(violations[0][1], len(violations) - 1)
    failures = list(data.get("failures") or [])
    if missed:
        return _and_more(_measurement_sentence(missed[0]), len(missed) - 1 + len(failures))
    if failures:
        return _and_more(failures[0], len(failures) - 1)
    return f"step {step.get('name')} failed"


PROBE_STATES = ("untouched", "written", "restored", "unknown")
TOO_UNCERTAIN = "too uncertain"  # calib.qc's verdict of a U above max_u_fraction of its limit


def too_uncertain(record: Mapping[str, Any]) -> bool:
    """The run's verification left the probe unjudged: its U was too large for its limits."""
    return (record.get("summary") or {}).get("verification") == TOO_UNCERTAIN


def _write_data(record: Mapping[str, Any]) -> Mapping[str, Any]:
    """The data of the run's last write step ({} without one)."""
    writes = [s for s in record.get("steps") or [] if s.get("name") == "write"]
    return (writes[-1].get("data") or {}) if writes else {}


def probe_state(record: Mapping[str, Any]) -> str:
    """What the probe's EEPROM holds after this run, from the write step's own account:
    ``untouched`` (nothing was written), ``written`` (this run's calibration, read back
    and active), ``restored`` (a failed write was rolled back to the previous calibration)
    or ``unknown`` (a write began and did not end in one of these: check the probe)."""
    if (record.get("summary") or {}).get("coefficients_written"):
        return "written"
    state = "untouched"
    for step in record.get("steps") or []:
        if step.get("name") != "write":
            continue
        data = step.get("data") or {}
        eeprom = data.get("eeprom")
        if eeprom in ("written", "restored", "unknown"):
            state = eeprom
        elif eeprom == "writing" or (eeprom is None and step.get("status") in (
                "running", "interrupted")):
            state = "unknown"  # the write may have begun and nothing says how it ended
    return state


def instruction(record: Mapping[str, Any]) -> str | None:
    """What the operator does with the unit now: from what its EEPROM holds, whatever
    ended the run."""
    status = record.get("status")
    summary = record.get("summary") or {}
    state = probe_state(record)
    if record.get("procedure") in ("qualify", "gauge", "check") and status in ("pass", "fail"):
        return _station_instruction(record)
    if status == "pass":
        return "calibrated: remove the probe" if state == "written" else None
    if status == "fail" and too_uncertain(record) and state != "written":
        return ("the probe was not judged and keeps its previous calibration: correct what "
                "the reason says, then calibrate it again")
    if status == "fail":
        if state == "written":
            return "set the probe aside for the line engineer: its new calibration failed the check"
        if state == "unknown":
            return ("set the probe aside for the line engineer: what its calibration is now is "
                    "not known (check its active calibration: rig run identify)")
        action = CAUSES.get(str(failure_cause(record)))
        if action:  # the same words the reason's cause gives: never two different ones
            return f"{action}; it keeps its previous calibration"
        return "set the probe aside for rework: it keeps its previous calibration"
    if status not in ("aborted", "interrupted", "error"):
        return None
    if state == "written":
        crc = summary.get("coefficients_crc")
        which = f" (CRC 0x{crc:08X})" if isinstance(crc, int) else ""
        if _write_data(record).get("verified") is False:  # found active after a lost run
            return (f"the probe holds this run's new calibration{which}, written but not "
                    "verified: set it aside for the line engineer")
        return (f"the probe holds this run's new calibration{which}, written and read back, "
                "but the run did not end normally: set it aside for the line engineer")
    if state == "unknown":
        return ("the probe's calibration is not known (its write did not end cleanly): check "
                "its active calibration (rig run identify) before it leaves the station")
    if state == "restored":
        return ("the write failed and the probe's previous calibration was put back: check "
                "the stand and the probe connections, then start again")
    if status == "aborted":
        return "nothing was written to the probe: start again when ready"
    if status == "interrupted":
        return "nothing was written to the probe: start again when ready"
    if status == "error":
        error = record.get("error") or {}
        if error.get("type") == "RecordsError":
            return ("nothing was written to the probe; the records disk is full or failing: "
                    "free space on it (or tell the line engineer), then start again")
        if error.get("exit_code") == 2:
            return "nothing was done to the probe: correct what the message says, then start again"
        if record.get("traceback"):
            return "nothing was written to the probe: tell the line engineer"
        return device_instruction(error)
    return None


def failure_cause(record: Mapping[str, Any]) -> str | None:
    """The likely cause the calibrator named for a failed run (calib.errors.CAUSES)."""
    step = _step(record, "fail")
    return None if step is None else (step.get("data") or {}).get("cause")


AGAIN = ("calibrate it again", "recapture")  # an action that is this station's next run


def next_step(record: Mapping[str, Any]) -> str:
    """What the operator does next with the unit in the fixture: ``remove`` it (a verdict,
    or a unit for rework), calibrate it ``again`` (a cause this station clears by itself:
    a reseat, a warm-up) or ``start`` again (nothing was judged)."""
    status = record.get("status")
    if status == "pass":
        return "remove"
    if status == "fail":
        if probe_state(record) == "written":
            return "remove"
        action = CAUSES.get(str(failure_cause(record)), "")
        return "again" if any(word in action for word in AGAIN) else "remove"
    return "start"


# the stand's errors and the probe's, by type name (records written before run.json named
# the device in error.device)
_STAND_ERRORS = ("StandError", "NoAnswer", "StandLimping", "ConnectionLost", "ExceptionReply",
                 "BadReply", "StandAlarm", "NotHomed", "MoveTimeout")


def device_instruction(error: Mapping[str, Any]) -> str:
    """What the operator does after a device error: what its cause asks for first (an
    emergency stop: release it), then start again; "call maintenance" when the operator
    cannot clear it."""
    alarms = error.get("alarms") if isinstance(error.get("alarms"), list) else []
    kind = str(error.get("type") or "")
    said = " ".join(str(a.get("meaning", "")) for a in alarms if isinstance(a, Mapping))
    if not alarms and kind == "StandAlarm":
        said = str(error.get("message") or "")  # an older record: the meanings are in it
    said = said.lower()
    axis = next((str(a.get("axis")) for a in alarms if isinstance(a, Mapping)), "")
    the_axis = f"the {axis} axis" if axis and axis != "stand" else "the stand"
    if "emergency stop" in said:
        return ("release the emergency stop and reset the stand's alarm, then start again "
                "(the run stopped with the stand)")
    if "over-travel" in said:
        return (f"{the_axis} ran onto a limit switch: move it back off the switch and reset "
                "the stand's alarm, then start again; if it happens again, call maintenance")
    if "stall" in said:
        return (f"check that nothing blocks {the_axis} and the probe is clamped, reset the "
                "stand's alarm, then start again; if it happens again, call maintenance")
    if alarms or kind == "StandAlarm":
        return f"call maintenance: {the_axis} is in alarm ({said or 'see the reason'})"
    device = error.get("device") or ("stand" if kind in _STAND_ERRORS else
                                     "probe" if kind.startswith("Probe") else None)
    if device == "stand":
        return ("check that the stand is powered and its cable to the station is plugged in, "
                "then start again; if it happens again, call maintenance")
    if device == "probe":
        return ("check the probe's cable and that the probe sits in the fixture, then start "
                "again; if it happens again, call maintenance")
    return "call maintenance: the station could not finish the run (see the reason)"



def _station_instruction(record: Mapping[str, Any]) -> str:
    """What to do after a qualification, a gauge study or a check (the unit is the
    station)."""
    passed = record.get("status") == "pass"
    if record.get("procedure") == "check":
        if passed:
            return "the station passed its check: remove the check standard"
        action = ((record.get("summary") or {}).get("check") or {}).get("action")
        return action or "the station failed its check: EOLs are refused until a check passes"
    if record.get("procedure") == "qualify":
        if passed:
            return "the station is qualified: remove the master probe"
        return ("the station is not qualified (EOLs are refused where it is required): "
                "correct what the reason says, then qualify it again")
    category = ((record.get("summary") or {}).get("msa") or {}).get("category")
    if passed and category == "conditionally acceptable":
        return ("the station's measurement system is conditionally acceptable (AIAG MSA: a "
                "%GRR over 10 %): it may calibrate; improve the stand or the captures when you "
                "can, and remove the master probe")
    if passed:
        return "the station's verification is repeatable enough: remove the master probe"
    return ("the station's verification is not repeatable enough for its limits: improve the "
            "stand or the captures (more samples), then study it again")
