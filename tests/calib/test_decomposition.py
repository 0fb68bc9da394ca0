import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calib.errors import CalibrationError, LeftHandedSensorError
from calib.model import SensorCalibration, decompose
from calib.synthetic import SensorErrors

small = st.floats(-0.2, 0.2)
angle = st.floats(-20.0, 20.0)
triple = st.tuples


@settings(max_examples=200, deadline=None)
@given(
    scale=triple(small, small, small),
    nonorth=triple(angle, angle, angle),
    misalign=triple(angle, angle, angle),
    counts=st.sampled_from([1.0, 200.0, 10_000.0]),
)
def test_decomposition_is_the_exact_inverse_of_the_error_model(scale, nonorth, misalign, counts):
    # Angles far beyond any small-angle approximation: recovered to float precision.
    e = SensorErrors(scale, nonorth, misalign, (0.0, 0.0, 0.0))
    d = e.calibration(counts, "g").decompose()
    np.testing.assert_allclose(d.sensitivity, counts * (1 + np.array(scale)), rtol=1e-11)
    np.testing.assert_allclose(d.nonorthogonality_deg, nonorth, atol=1e-9)
    np.testing.assert_allclose(d.misalignment_deg, misalign, atol=1e-9)
    np.testing.assert_allclose(d.scale_error(counts), scale, atol=1e-11)


def test_identity_has_nothing_to_report():
    d = SensorCalibration(np.eye(3), np.zeros(3), "g").decompose()
    assert d.sensitivity == pytest.approx((1, 1, 1))
    assert d.nonorthogonality_deg == pytest.approx((0, 0, 0), abs=1e-12)
    assert d.misalignment_deg == pytest.approx((0, 0, 0), abs=1e-12)


def test_a_pure_rotation_is_all_misalignment():
    e = SensorErrors((0, 0, 0), (0, 0, 0), (0, 0, 30.0), (0, 0, 0))
    d = e.calibration(1.0, "g").decompose()
    assert d.misalignment_deg == pytest.approx((0, 0, 30.0))
    assert d.nonorthogonality_deg == pytest.approx((0, 0, 0), abs=1e-12)


def test_left_handed_matrix_is_refused_with_a_reason():
    with pytest.raises(LeftHandedSensorError, match="inverted"):
        decompose(np.diag([1.0, -1.0, 1.0]))
    assert issubclass(LeftHandedSensorError, CalibrationError)
    assert issubclass(CalibrationError, ValueError)


def test_to_dict_is_plain_json_data():
    d = SensorErrors((0.01, 0, 0), (1, 2, 3), (0, 0, 0), (0, 0, 0)).calibration(2.0, "g")
    doc = d.decompose().to_dict()
    assert set(doc) == {"sensitivity", "nonorthogonality_deg", "misalignment_deg"}
    assert all(isinstance(x, float) for v in doc.values() for x in v)
