import numpy as np
import pytest

from calib.model import (
    FORMAT,
    CoefficientsFormatError,
    ProbeCoefficients,
    ReferenceField,
    SensorCalibration,
)


def _coefficients() -> ProbeCoefficients:
    rng = np.random.default_rng(7)
    return ProbeCoefficients(
        accelerometer=SensorCalibration(
            np.eye(3) + 0.01 * rng.normal(size=(3, 3)), [1, -2, 3], "g"
        ),
        magnetometer=SensorCalibration(np.eye(3) * 0.005, [100.5, 0, -7], "uT"),
        reference=ReferenceField(58.2, 52.1),
        method="two-stage",
        serial="PR-000123",
        fit={"rms": np.float64(0.01), "per_pose": np.arange(3), "bad": float("nan")},
    )


def test_apply_is_matrix_times_raw_minus_bias_for_many_readings():
    cal = _coefficients().accelerometer
    raw = np.random.default_rng(1).normal(size=(10, 3))
    expected = np.array([cal.matrix @ (r - cal.bias) for r in raw])
    np.testing.assert_allclose(cal.apply(raw), expected, atol=1e-12)


def test_json_round_trip():
    c = _coefficients()
    back = ProbeCoefficients.from_json(c.to_json())
    assert back.accelerometer == c.accelerometer
    assert back.magnetometer == c.magnetometer
    assert back.reference == c.reference
    assert back.serial == "PR-000123" and back.method == "two-stage"
    assert back.fit == {"rms": 0.01, "per_pose": [0, 1, 2], "bad": None}
    assert '"format": "' + FORMAT + '"' in c.to_json()


def test_unknown_format_refused():
    doc = _coefficients().to_dict()
    doc["format"] = "rig-coefficients/2"
    with pytest.raises(CoefficientsFormatError, match="format: expected 'rig-coefficients/1'"):
        ProbeCoefficients.from_dict(doc)


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda d: d.pop("magnetometer"), "magnetometer: missing"),
        (lambda d: d["accelerometer"].update(matrix=[[1, 0], [0, 1]]), "shape"),
        (lambda d: d["accelerometer"].update(bias=[0, "x", 0]), r"bias\[1\]: expected a number"),
        (lambda d: d["magnetometer"].update(matrix=[[0] * 3] * 3), "singular"),
        (lambda d: d["reference"].update(dip_deg="58"), "reference.dip_deg"),
    ],
)
def test_malformed_documents_name_the_key(mutate, message):
    doc = _coefficients().to_dict()
    mutate(doc)
    with pytest.raises(CoefficientsFormatError, match=message):
        ProbeCoefficients.from_dict(doc)


def test_not_json():
    with pytest.raises(CoefficientsFormatError, match="not JSON"):
        ProbeCoefficients.from_json("{nope")
