import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calib.errors import CalibrationError, LeftHandedSensorError
from calib.model import SensorCalibration, decompose, decomposition_errors
from calib.synthetic import SensorErrors

small = st.floats(-0.2, 0.2)
angle = st.floats(-20.0, 20.0)
triple = st.tuples


# an exact inverse, asserted to float precision, which a wrong formula misses at nearly
# every draw: 50 draws over the whole box (and hypothesis' edge cases), not 200
@settings(max_examples=50, deadline=None)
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


def test_decomposition_standard_errors_match_a_monte_carlo_of_the_matrix():
    # a realistic accelerometer matrix and a correlated covariance of its 9 elements
    e = SensorErrors((0.03, -0.02, 0.01), (1.5, -0.8, 0.6), (2.0, -1.0, 3.0), (0, 0, 0))
    m = e.calibration(10_000.0, "g").matrix
    rng = np.random.default_rng(7)
    a = rng.normal(size=(9, 9))
    cov = (a @ a.T) * (2e-8 * np.abs(m).max()) ** 2 / 9
    se = decomposition_errors(m, cov)
    draws = rng.multivariate_normal(m.ravel(), cov, size=4000)
    values = np.array([
        [*d.sensitivity, *d.nonorthogonality_deg, *d.misalignment_deg]
        for d in (decompose(x.reshape(3, 3)) for x in draws)
    ])
    expected = np.array([*se.sensitivity, *se.nonorthogonality_deg, *se.misalignment_deg])
    # the sample std of 4000 draws is within ~3.5 % of the truth (3 σ of its own error)
    np.testing.assert_allclose(values.std(axis=0, ddof=1), expected, rtol=0.04)
    zero = decomposition_errors(m, np.zeros((9, 9)))
    assert zero.sensitivity == (0.0, 0.0, 0.0)
