"""Why the calibrator refuses data. Every error names the problem and where it is.

All are ``ValueError`` subclasses (bad input, never a bug), so a caller can catch
``CalibrationError`` as a whole; the CLI maps it to exit code 2.
"""

from __future__ import annotations

from collections.abc import Mapping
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
}


class CalibrationError(ValueError):
    """The data cannot support a calibration, or a coefficients document is invalid.

    ``details``: what the calibrator found, as plain data for a record (e.g. the
    consistency block of the fit: every inconsistent pose with its cause); a refusal of
    the captures also names its likely ``cause`` (one of ``CAUSES``) and the ``poses`` it
    means there."""

    def __init__(self, message: str, details: Mapping[str, Any] | None = None) -> None:
        super().__init__(message)
        self.details: Mapping[str, Any] = details or {}

    @property
    def cause(self) -> str | None:
        return self.details.get("cause")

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


class SaturatedReadingError(InputDataError):
    """A reading at the sensor's output limit: the true value is unknown."""


class DegenerateGeometryError(CalibrationError):
    """The poses do not span enough orientations to determine a sensor's calibration."""


class NotAnEllipsoidError(CalibrationError):
    """The readings of a sensor do not lie on an ellipsoid (wrong data, or a broken axis)."""


class LeftHandedSensorError(CalibrationError):
    """A sensor's axes form a left-handed triad: an axis is wired or mounted inverted."""


class FieldMismatchError(CalibrationError):
    """The magnetometer disagrees with the reference field (|B| or dip)."""


class InconsistentPoseError(CalibrationError):
    """Poses whose readings disagree with the others beyond their noise; ``findings``
    names each (calib.consistency.PoseFinding): a recapture may cure them, unless there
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


class StandGeometryError(CalibrationError):
    """The captures show a stand whose geometry (axis perpendicularity, encoder scale) is
    not the one the fit held: the station's qualification no longer holds (or there is
    none). Neither the probe nor its seat is at fault."""


class MisfitError(CalibrationError):
    """The captures as a whole do not fit the model within their noise (the χ² gate)."""


class SensorAxisError(CalibrationError):
    """An axis of a sensor is stuck, clipped at a rail or far noisier than it should be:
    the probe itself is faulty (calib.noise.axis_faults)."""


class FitFailedError(CalibrationError):
    """The optimiser did not converge on this data."""
