import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calib import frames

DIP = 58.0
C, S = np.cos(np.radians(DIP)), np.sin(np.radians(DIP))


# Hand-computed cases: (A, I, T) -> G, B (unit field, dip 58°). Each would change under a
# sign error in one of the elementary rotations or angle formulas.
HAND_CASES = [
    # level, heading north, toolface 0: gravity on +z, field north and down
    ((0, 0, 0), (0, 0, 1), (C, 0, S)),
    # nose up 30°: gravity gains a negative x (tool axis) component
    (
        (0, 30, 0),
        (-0.5, 0, np.sqrt(3) / 2),
        (C * np.sqrt(3) / 2 - S * 0.5, 0, C * 0.5 + S * np.sqrt(3) / 2),
    ),
    # toolface 90°: the probe rolled right, gravity now along +y
    ((0, 0, 90), (0, 1, 0), (C, S, 0)),
    # heading east: north is on the probe's left (−y)
    ((90, 0, 0), (0, 0, 1), (0, -C, S)),
    # heading west: north on the right
    ((270, 0, 0), (0, 0, 1), (0, C, S)),
    # heading south: field points back along −x
    ((180, 0, 0), (0, 0, 1), (-C, 0, S)),
    # nose down 90°: gravity along +x
    ((0, -90, 0), (1, 0, 0), (S, 0, -C)),
]


@pytest.mark.parametrize(("pose", "g_expected", "b_expected"), HAND_CASES)
def test_hand_computed_vectors(pose, g_expected, b_expected):
    g = frames.gravity_vector(*pose)
    b = frames.field_vector(*pose, DIP)
    np.testing.assert_allclose(g, g_expected, atol=1e-15)
    np.testing.assert_allclose(b, b_expected, atol=1e-15)


@pytest.mark.parametrize(("pose", "g", "b"), [c for c in HAND_CASES if abs(c[0][1]) < 90])
def test_hand_computed_angles(pose, g, b):
    az, inc, tf = frames.attitude(np.array(g, float), np.array(b, float))
    assert inc == pytest.approx(pose[1], abs=1e-12)
    assert frames.wrap_deg(tf - pose[2]) == pytest.approx(0, abs=1e-12)
    assert frames.wrap_deg(az - pose[0]) == pytest.approx(0, abs=1e-12)


def test_gravity_is_the_third_row_of_r():
    r = frames.rotation_matrix(33.0, -12.0, 250.0)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-15)
    assert np.linalg.det(r) == pytest.approx(1.0)
    np.testing.assert_allclose(frames.gravity_vector(33.0, -12.0, 250.0), r.T @ [0, 0, 1])


angles = st.floats(0.0, 360.0, exclude_max=True, allow_nan=False)
inclinations = st.floats(-89.9, 89.9, allow_nan=False)


@settings(max_examples=300, deadline=None)
@given(
    az=angles, inc=inclinations, tf=angles,
    dip=st.floats(-85, 85), field=st.floats(1e-3, 1e3),
)
def test_round_trip_is_exact(az, inc, tf, dip, field):
    g = frames.gravity_vector(az, inc, tf)
    b = frames.field_vector(az, inc, tf, dip, field)
    got = frames.attitude(g, b)
    assert abs(got.inclination_deg - inc) < 1e-9
    assert abs(frames.wrap_deg(got.toolface_deg - tf)) < 1e-9
    assert abs(frames.wrap_deg(got.azimuth_deg - az)) < 1e-9
    assert abs(frames.dip_deg(g, b) - dip) < 1e-9


@settings(max_examples=50, deadline=None)
@given(az=angles, tf=angles, scale=st.floats(0.1, 10.0))
def test_round_trip_is_independent_of_vector_length(az, tf, scale):
    # INC/TF/AZ are ratios: a calibrated vector a little off 1 g must give the same angles.
    g = frames.gravity_vector(az, 45.0, tf)
    b = frames.field_vector(az, 45.0, tf, DIP, 52.0)
    a1, a2 = frames.attitude(g, b), frames.attitude(scale * g, b / scale)
    assert np.all(np.abs(frames.wrap_deg(np.subtract(a1, a2))) < 1e-9)


def test_vectorised_over_many_poses():
    rng = np.random.default_rng(1)
    az = rng.uniform(0, 360, 1000)
    inc = rng.uniform(-89, 89, 1000)
    tf = rng.uniform(0, 360, 1000)
    g = frames.gravity_vector(az, inc, tf)
    b = frames.field_vector(az, inc, tf, DIP, 52.0)
    assert g.shape == b.shape == (1000, 3)
    got = frames.attitude(g, b)
    assert np.max(np.abs(frames.wrap_deg(got.azimuth_deg - az))) < 1e-9
    assert np.max(np.abs(got.inclination_deg - inc)) < 1e-9
    assert np.max(np.abs(frames.wrap_deg(got.toolface_deg - tf))) < 1e-9


@pytest.mark.parametrize("inc", [90.0, -90.0])
def test_azimuth_and_toolface_undefined_when_vertical(inc):
    g = frames.gravity_vector(123.0, inc, 45.0)
    b = frames.field_vector(123.0, inc, 45.0, DIP)
    got = frames.attitude(g, b)
    assert got.inclination_deg == pytest.approx(inc, abs=1e-12)
    assert np.isnan(got.azimuth_deg)
    assert np.isnan(got.toolface_deg)


def test_azimuth_defined_just_off_vertical():
    g = frames.gravity_vector(123.0, 89.999, 45.0)
    b = frames.field_vector(123.0, 89.999, 45.0, DIP)
    assert frames.azimuth_deg(g, b) == pytest.approx(123.0, abs=1e-6)


def test_wrap_deg():
    got = frames.wrap_deg([359.0, -181.0, 180.0, 0.5])
    np.testing.assert_allclose(got, [-1.0, 179.0, -180.0, 0.5])


rotation_vectors = st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3).map(np.array)


@given(rotation_vectors)
@settings(max_examples=200, deadline=None)
def test_rotation_vectors_and_matrices_agree_with_scipy(v):
    from scipy.spatial.transform import Rotation

    m = frames.rotvec_matrix(v)
    np.testing.assert_allclose(m, Rotation.from_rotvec(v).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(frames.matrix_rotvec(m), Rotation.from_matrix(m).as_rotvec(),
                               atol=1e-9)


@pytest.mark.parametrize("angle", [0.0, 1e-9, 1e-5, 1e-3, np.pi - 1e-7, np.pi])
@pytest.mark.parametrize("axis", [(1, 0, 0), (0, 1, 0), (0, 0, 1), (1, -2, 0.5)])
def test_rotation_vectors_near_zero_and_half_a_turn(angle, axis):
    v = angle * np.asarray(axis, float) / np.linalg.norm(axis)
    m = frames.rotvec_matrix(v)
    np.testing.assert_allclose(m @ m.T, np.eye(3), atol=1e-14)
    assert np.linalg.det(m) == pytest.approx(1.0, abs=1e-14)
    back = frames.matrix_rotvec(m)
    if angle < np.pi - 1e-3:
        np.testing.assert_allclose(back, v, atol=1e-12)
    else:  # at half a turn ±v are the same rotation
        np.testing.assert_allclose(frames.rotvec_matrix(back), m, atol=1e-12)


def test_rotation_vectors_in_batches():
    v = np.random.default_rng(1).normal(size=(4, 5, 3))
    m = frames.rotvec_matrix(v)
    assert m.shape == (4, 5, 3, 3)
    np.testing.assert_allclose(m[2, 3], frames.rotvec_matrix(v[2, 3]), atol=0)
