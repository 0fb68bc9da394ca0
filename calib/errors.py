"""Why the calibrator refuses data. Every error names the problem and where it is.

All are ``ValueError`` subclasses (bad input, never a bug), so a caller can catch
``CalibrationError`` as a whole; the CLI maps it to exit code 2.
"""

from __future__ import annotations


class CalibrationError(ValueError):
    """The data cannot support a calibration, or a coefficients document is invalid."""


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
    """A pose whose readings disagree with the others: it moved, slipped or was disturbed."""


class FitFailedError(CalibrationError):
    """The optimiser did not converge on this data."""
