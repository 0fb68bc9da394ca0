import numpy as np
import pytest

from calib import frames
from calib.ellipsoid import fit_ellipsoid
from procedures.posesets import (
    PoseSetError,
    available_pose_sets,
    load_pose_set,
    parse_pose_set,
)
from rig.errors import BadInput

RS3_INCLINATION_TRAVEL_DEG = 95.0


def test_default_calibration_set_is_shipped_and_fit_for_the_fit():
    ps = load_pose_set("calibration")
    assert ps.name == "calibration" and len(ps) >= 24
    assert len(set(ps.ids)) == len(ps)
    p = ps.as_array()
    assert np.all(np.abs(p[:, 1]) <= RS3_INCLINATION_TRAVEL_DEG)
    # the geometry both ellipsoids need, for any probe (it is affine-invariant)
    g = frames.gravity_vector(*p.T)
    b = frames.field_vector(*p.T, 58.0)
    for vectors in (g, b):
        geometry = fit_ellipsoid(vectors, "sensor").geometry
        assert geometry.spread > 0.3 and geometry.quadric_margin > 0.3
    assert "calibration" in available_pose_sets()


def test_a_pose_set_loads_from_a_path(tmp_path):
    f = tmp_path / "mine.toml"
    f.write_text(
        'poses = [{ id = "A", azimuth_deg = 1, inclination_deg = -2.5, toolface_deg = 3 }]'
    )
    ps = load_pose_set(f)
    assert ps.name == "mine" and ps.description == "" and ps.source == str(f)
    assert ps.poses[0] == ("A", frames.Pose(1.0, -2.5, 3.0))
    assert load_pose_set(str(f)).poses == ps.poses


def _pose(**kw):
    entry = {"id": "P1", "azimuth_deg": 0, "inclination_deg": 0, "toolface_deg": 0} | kw

    def toml(v):
        return str(v).lower() if isinstance(v, bool) else repr(v).replace("'", '"')

    return "{ " + ", ".join(f"{k} = {toml(v)}" for k, v in entry.items()) + " }"


@pytest.mark.parametrize(
    ("poses", "message"),
    [
        ([_pose(), _pose()], r"poses\[1\] \(id 'P1'\): id: duplicate of poses\[0\]"),
        ([_pose(inclination_deg=95)], r"inclination_deg: expected a number in -90 … 90, got 95"),
        ([_pose(azimuth_deg="north")], r"azimuth_deg: expected a number, got 'north'"),
        ([_pose(toolface_deg=True)], r"toolface_deg: expected a number, got True"),
        ([_pose(inclinaton_deg=5)], r"inclinaton_deg: unknown key"),
        (['{ id = "P1", azimuth_deg = 0, inclination_deg = 0 }'], r"toolface_deg: missing"),
        ([_pose(id="")], r"id: expected non-empty text"),
        ([], r"poses: expected a non-empty array"),
    ],
)
def test_malformed_pose_sets_name_the_file_pose_and_key(poses, message):
    text = "poses = [\n" + ",\n".join(poses) + "\n]\n"
    with pytest.raises(PoseSetError, match=rf"^my.toml: .*{message}"):
        parse_pose_set(text, "my.toml", "my")


def test_other_file_problems():
    with pytest.raises(PoseSetError, match="not valid TOML"):
        parse_pose_set("poses = [", "x.toml", "x")
    with pytest.raises(PoseSetError, match="colour: unknown key"):
        parse_pose_set('colour = "red"\nposes = []', "x.toml", "x")
    with pytest.raises(PoseSetError, match=r"no such pose set \(available: .*calibration"):
        load_pose_set("nonexistent")
    with pytest.raises(PoseSetError, match="cannot read"):
        load_pose_set("/no/such/dir/set.toml")
    assert issubclass(PoseSetError, BadInput)
