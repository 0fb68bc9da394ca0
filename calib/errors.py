"""Why the calibrator refuses data. Every error names the problem and where it is.

All are ``ValueError`` subclasses (bad input, never a bug), so a caller can catch
``CalibrationError`` as a whole; the CLI maps it to exit code 2.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any


class CalibrationError(ValueError):
    """The data cannot support a calibration, or a coefficients document is invalid.

    ``details``: what the calibrator found, as plain data for a record (e.g. the
    consistency block of the fit: every inconsistent pose with its cause)."""

    def __init__(self, message: str, details: Mapping[str, Any] | None = None) -> None:
        super().__init__(message)
        self.details: Mapping[str, Any] = details or {}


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


class FitFailedError(CalibrationError):
    """The optimiser did not converge on this data."""
