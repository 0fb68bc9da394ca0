"""rig: the software of the bench-rig end-of-line calibration station."""

__version__ = "0.1.0"
