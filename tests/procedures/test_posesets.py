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


@pytest.mark.parametrize("name", sorted(available_pose_sets()))
def test_the_stand_offsets_are_identifiable_on_every_shipped_set(name):
    # from the Fisher information of the joint model (calib.refine) at the bench's noise
    # and the sim stand's repeatability, for a few random probes: the stand's azimuth and
    # inclination zero are determined, and not confused with the dip, each other or any
    # single coefficient
    from calib import bench
    from calib.refine import (
        AZIMUTH_ZERO_PARAM,
        DIP_PARAM,
        INCLINATION_ZERO_PARAM,
        PoseNoise,
        fisher_information,
    )
    from calib.synthetic import draw_probe_truth

    p = load_pose_set(name).as_array()
    rng = np.random.default_rng(0)
    a, i = AZIMUTH_ZERO_PARAM, INCLINATION_ZERO_PARAM
    for _ in range(5):
        theta = bench.truth_theta(draw_probe_truth(rng), 58.0, 52.0)
        info = fisher_information(p, theta, 52.0, PoseNoise.of(len(p), 2.0, 2.08, 0.003))
        cov = np.linalg.inv(info)
        se = np.sqrt(np.diag(cov))
        corr = cov / np.outer(se, se)
        assert np.degrees(se[a]) < 0.02 and np.degrees(se[i]) < 0.01
        assert abs(corr[a, i]) < 0.3 and abs(corr[a, DIP_PARAM]) < 0.3
        assert abs(corr[i, DIP_PARAM]) < 0.3
        assert np.abs(corr[[a, i], :24]).max() < 0.8
