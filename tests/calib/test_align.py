import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calib import align, frames
from calib.errors import LeftHandedSensorError


def _rotation(rotvec_deg):
    return Rotation.from_rotvec(np.radians(rotvec_deg)).as_matrix()


def test_wahba_recovers_a_large_rotation_exactly(rng):
    ref = rng.normal(size=(20, 3))
    q = _rotation([25.0, -40.0, 70.0])
    body = ref @ q  # ref = Q·body
    np.testing.assert_allclose(align.wahba(body, ref, "s"), q, atol=1e-12)


def test_wahba_refuses_a_reflection(rng):
    ref = rng.normal(size=(20, 3))
    body = ref * [1.0, -1.0, 1.0]
    with pytest.raises(LeftHandedSensorError, match="s: the axes form a left-handed triad"):
        align.wahba(body, ref, "s")


def test_accelerometer_alignment_is_exact_for_large_misalignment(poses):
    g = frames.gravity_vector(*poses.T)
    q = _rotation([8.0, -12.0, 15.0])
    a = align.align_accelerometer(g @ q, g)  # sphere vectors u with Q·u = g
    np.testing.assert_allclose(a.rotation, q, atol=1e-10)
    assert a.rms_residual_deg < 1e-9 and a.dip_deg is None


@pytest.mark.parametrize("dip", [58.0, -30.0, 75.0])
def test_magnetometer_alignment_and_dip_are_exact(poses, dip):
    r = frames.rotation_matrix(*poses.T)
    b = frames.field_vector(*poses.T, dip)
    q = _rotation([-5.0, 9.0, 20.0])
    est = align.align_magnetometer(b @ q, r[:, 2, :], r, None)
    np.testing.assert_allclose(est.rotation, q, atol=1e-9)
    assert est.dip_deg == pytest.approx(dip, abs=1e-8)
    assert align.estimate_dip_deg(b @ q, r) == pytest.approx(dip, abs=1e-4)
    given = align.align_magnetometer(b @ q, r[:, 2, :], r, dip)
    np.testing.assert_allclose(given.rotation, q, atol=1e-9)
    assert given.dip_deg == dip
