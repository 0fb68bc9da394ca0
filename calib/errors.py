"""Why the calibrator refuses data. Every error names the problem and where it is.

All are ``ValueError`` subclasses (bad input, never a bug), so a caller can catch
``CalibrationError`` as a whole; the CLI maps it to exit code 2.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

# The likely causes a refusal names (``details["cause"]``), each with what to do.
CAUSES: dict[str, str] = {
    "stand geometry": "the stand no longer matches its qualification: qualify the station",
    "seat turn": "reseat the probe and calibrate it again",
    "stand read-back": "recapture the poses named; if it recurs, check the stand's encoders",
    "magnetic disturbance": "keep magnetic objects away from the stand, then recapture the "
                            "poses named",
    "magnetic seat": "the seat may be magnetised: qualify the station",
    "stuck axis": "set the probe aside for rework: a sensor axis does not respond",
    "clipped axis": "set the probe aside for rework: a sensor axis is at its rail",
    "noisy axis": "set the probe aside for rework: a sensor axis is far noisier than the others",
    "temperature": "let the probe reach a steady temperature (warm-up), then calibrate it again",
    "vibration": "stop what shakes the stand (or the probe in its seat), then calibrate it again",
    "magnetic object": "a magnetised object near the stand bends the field as the stand turns "
                       "the probe (a tool on the bench, a steel cart or cabinet): take it away, "
                       "then calibrate the probe again",
    "magnetic fixture": "a magnetic part of the stand's cradle turns with it (a steel fixture, "
                        "clamp or screw): replace it with a non-magnetic one or demagnetise it, "
                        "qualify the station, then calibrate the probe again",
    "magnetisation jump": "the probe's own magnetisation changed during the tour (a knock, a "
                          "magnet near it): demagnetise (degauss) the probe, then calibrate "
                          "it again",
    "accelerometer nonlinearity": "set the probe aside for repair: its accelerometer is not "
                                  "linear (a linear calibration cannot correct it)",
    "reference field": "correct the site's reference field ([earth]) or keep magnetic objects "
                       "away from the stand, then calibrate the probe again",
    "sensitivity": "check the probe's type and identity (its nominal sensitivities): the "
                   "sensor is not the nominal one or is faulty",
    "inverted axis": "set the probe aside for repair: a sensor axis is wired or mounted "
                     "inverted",
    "pose set": "calibrate on a pose set that spreads over azimuth, inclination and toolface "
                "(rig posesets)",
    "fit failed": "capture the probe again; if it recurs, set it aside for the line engineer "
                  "(its readings cannot be fitted)",
    "input": "correct what the message names (the captures or the options), then fit again",
}


class CalibrationError(ValueError):
    """The data cannot support a calibration, or a coefficients document is invalid.

    ``details``: what the calibrator found, as plain data for a record (e.g. the
    consistency block of the fit: every inconsistent pose with its cause); a refusal of
    the captures also names its likely ``cause`` (one of ``CAUSES``) and the ``poses`` it
    means there."""

    default_cause = "fit failed"  # the cause of a refusal that names none (CAUSES)

    def __init__(self, message: str, details: Mapping[str, Any] | None = None) -> None:
        super().__init__(message)
        self.details: Mapping[str, Any] = details or {}

    @property
    def cause(self) -> str:
        return self.details.get("cause") or self.default_cause

    @property
    def poses(self) -> tuple[str, ...]:
        return tuple(self.details.get("poses") or ())

    def to_dict(self) -> dict[str, Any]:
        """The refusal as plain data: what, why, where, what to do."""
        return {
            "refusal": type(self).__name__,
            "reason": str(self),
            "cause": self.cause,
            "poses": list(self.poses),
            "action": CAUSES.get(self.cause or ""),
            **{k: v for k, v in self.details.items() if k not in ("cause", "poses")},
        }


class InputDataError(CalibrationError):
    """Arrays of the wrong shape, NaN or infinite values, too few poses."""

    default_cause = "input"


class SaturatedReadingError(InputDataError):
    """A reading at the sensor's output limit: the true value is unknown."""

    default_cause = "clipped axis"


class DegenerateGeometryError(CalibrationError):
    """The poses do not span enough orientations to determine a sensor's calibration."""

    default_cause = "pose set"


class NotAnEllipsoidError(CalibrationError):
    """The readings of a sensor do not lie on an ellipsoid (wrong data, or a broken axis)."""


class LeftHandedSensorError(CalibrationError):
    """A sensor's axes form a left-handed triad: an axis is wired or mounted inverted."""

    default_cause = "inverted axis"


class FieldMismatchError(CalibrationError):
    """The magnetometer disagrees with the reference field (|B| or dip)."""

    default_cause = "reference field"


class InconsistentPoseError(CalibrationError):
    """Poses whose readings disagree with the others beyond their noise; ``findings``
    names each (calib.diagnosis.PoseFinding): a recapture may cure them, unless there
    were more than may be left out (``recapturable`` False)."""

    def __init__(
        self,
        message: str,
        findings: tuple = (),
        details: Mapping[str, Any] | None = None,
        recapturable: bool = True,
    ) -> None:
        super().__init__(message, details)
        self.findings = findings
        self.recapturable = recapturable


class ProbeMovedError(CalibrationError):
    """The probe turned in its seat part-way through the captures (a change point):
    no recapture of single poses can cure it."""

    default_cause = "seat turn"


class StandGeometryError(CalibrationError):
    """The captures show a stand whose geometry (axis perpendicularity, encoder scale) is
    not the one the fit held: the station's qualification no longer holds (or there is
    none). Neither the probe nor its seat is at fault."""

    default_cause = "stand geometry"


class MisfitError(CalibrationError):
    """The captures as a whole do not fit the model within their noise (the χ² gate)."""

    default_cause = "vibration"


class MagneticFieldError(CalibrationError):
    """The magnetometer sees a field that is not the site's (the accelerometer agrees with
    every pose): a magnetised object near the stand, a magnetic part of its cradle, or the
    probe's own magnetisation changed during the tour."""

    default_cause = "magnetic object"


class NonlinearSensorError(CalibrationError):
    """A sensor's output is not linear in what it measures: the probe itself is faulty."""

    default_cause = "accelerometer nonlinearity"


class SensorAxisError(CalibrationError):
    """An axis of a sensor is stuck, clipped at a rail or far noisier than it should be:
    the probe itself is faulty (calib.noise.axis_faults)."""


class FitFailedError(CalibrationError):
    """The optimiser did not converge on this data."""


def named(exc: CalibrationError, pose_ids: Sequence[str]) -> CalibrationError:
    """The refusal with its cause and the poses it means set: a refusal of the whole set of
    captures (a pose set, a reference field, a fit that failed) means every pose."""
    if not exc.poses or "cause" not in exc.details:
        exc.details = {**exc.details, "cause": exc.cause,
                       "poses": list(exc.poses) or [str(p) for p in pose_ids]}
    return exc
