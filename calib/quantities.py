"""The six verification quantities, once: every module takes their keys, units and words
from this table (``calib.qc`` judges them, the records, reasons, reports, charts and the
gauge study name them). Plain data without numpy, so that the command line can read it
without loading the mathematics."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Quantity:
    key: str  # the short name: keys of max_u, p_exceed_…, grr_…_percent
    label: str  # on a chart or in a sentence: "INC"
    name: str  # in words: "inclination"
    words: str  # a report's row: "inclination (INC)", "(|B| − F) / F"
    error_field: str  # the field of calib.qc.PoseErrors
    record_key: str  # a pose's error in a run record (its unit: ``unit``)
    limit_key: str  # the field of calib.qc.Limits and the [limits] key
    unit: str  # of the records and the limit: "deg", "g" or "fraction"
    symbol: str  # after a number in a sentence: "°", " g", " of the field"

    @property
    def max_key(self) -> str:
        """The verification's measurement of the largest |error| over the poses."""
        return f"max_{self.record_key}"

    @property
    def rms_key(self) -> str:
        """The root mean square of the errors over the poses (a fit's residuals)."""
        return f"rms_{self.record_key}"


QUANTITIES = (
    Quantity("inc", "INC", "inclination", "inclination (INC)", "inc_err_deg", "inc_err_deg",
             "inclination_deg", "deg", "°"),
    Quantity("tf", "TF", "toolface", "toolface (TF)", "tf_err_deg", "tf_err_deg",
             "toolface_deg", "deg", "°"),
    Quantity("az", "AZ", "azimuth", "azimuth (AZ)", "az_err_deg", "az_err_deg",
             "azimuth_deg", "deg", "°"),
    Quantity("gravity", "|G|", "|G|", "|G| − 1 g", "gravity_err_g", "gravity_err_g",
             "gravity_g", "g", " g"),
    Quantity("field", "|B|", "|B|", "(|B| − F) / F", "field_err", "field_err_fraction",
             "field_fraction", "fraction", " of the field"),
    Quantity("dip", "dip", "dip", "dip", "dip_err_deg", "dip_err_deg", "dip_deg", "deg", "°"),
)  # fmt: skip
BY_KEY = {q.key: q for q in QUANTITIES}
INC, TF, AZ, GRAVITY, FIELD, DIP = QUANTITIES
ANGLES = (INC, TF, AZ)  # the three angles, in the records' order


# the station's terms an intermediate check reports (calib.check, procedures/check.py): the
# seat's field (nT, the probe's frame) and tilt, its toolface zero, the stand's zero offsets
# and geometry — the qualification's measurement names, each with its unit
CHECK_TERMS = (
    ("seat_field_x_nt", "nT"), ("seat_field_y_nt", "nT"), ("seat_field_z_nt", "nT"),
    ("seat_tilt_y_deg", "deg"), ("seat_tilt_z_deg", "deg"), ("toolface_zero_deg", "deg"),
    ("stand_azimuth_zero_deg", "deg"), ("stand_inclination_zero_deg", "deg"),
    ("stand_inclination_axis_tilt_deg", "deg"), ("stand_toolface_axis_tilt_deg", "deg"),
    ("stand_encoder_scale_azimuth_ppm", "ppm"), ("stand_encoder_scale_inclination_ppm", "ppm"),
    ("stand_encoder_scale_toolface_ppm", "ppm"),
)  # fmt: skip
