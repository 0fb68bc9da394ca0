import numpy as np
import pytest

from calib import blind, design, frames, information, tour
from calib.ellipsoid import fit_ellipsoid
from procedures.posesets import (
    PoseSetError,
    available_pose_sets,
    load_pose_set,
    parse_pose_set,
)
from rig.errors import BadInput
from rig.stand.map import RS3, kinematics

RS3_INCLINATION_TRAVEL_DEG = 95.0


def test_the_default_sets_are_one_tour_with_both_roles_fit_for_the_fit():
    ps = load_pose_set("default")
    assert ps.name == "default" and ps.roles is not None
    cal, val = ps.role("calibration"), ps.role("validation")
    assert len(cal) == 10 and len(val) == 8 and len(cal) + len(val) == len(ps)
    assert ps.samples == {"calibration": 50, "validation": 10}
    p = ps.as_array()
    assert np.all(np.abs(p[:, 1]) <= RS3_INCLINATION_TRAVEL_DEG)
    # the geometry both ellipsoids need, for any probe (it is affine-invariant), with the
    # design's margin over what the fit refuses
    c = cal.as_array()
    for vectors in (frames.gravity_vector(*c.T), frames.field_vector(*c.T, 58.0)):
        geometry = fit_ellipsoid(vectors, "sensor").geometry
        assert geometry.spread > design.MIN_SPREAD
        assert geometry.quadric_margin > design.MIN_QUADRIC_MARGIN
    # validation sees orientations the fit never saw, and has no blind direction
    apart = information.orientation_distance_deg(val.as_array()[:, None], c[None])
    assert apart.min() >= 15.0 - 1e-9
    assert not blind.blind_directions(val.as_array()).blind
    # the file's order is the least-time tour from home
    kin = kinematics(RS3)
    assert tour.tour_time(p, kin).moves_s == pytest.approx(tour.best_order(p, kin).moves_s)


def test_todays_sets_are_kept_by_name():
    assert {"default", "calibration-24", "validation-16"} <= set(available_pose_sets())
    cal, val = load_pose_set("calibration-24"), load_pose_set("validation-16")
    assert (len(cal), len(val)) == (24, 16) and cal.roles is None
    assert cal.role("validation") is cal  # a set without roles serves whichever names it
    assert load_pose_set("calibration-24", "calibration").poses == cal.poses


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
        ([_pose(role="both")], r"role: expected one of 'calibration', 'validation', got 'both'"),
        (
            [_pose(role="calibration"), _pose(id="P2")],
            r"poses\[1\] \(id 'P2'\): role: missing, but poses\[0\] has a role",
        ),
        ([_pose(), _pose(id="P2", role="validation")], r"role: given, but poses\[0\] has none"),
    ],
)
def test_malformed_pose_sets_name_the_file_pose_and_key(poses, message):
    text = "poses = [\n" + ",\n".join(poses) + "\n]\n"
    with pytest.raises(PoseSetError, match=rf"^my.toml: .*{message}"):
        parse_pose_set(text, "my.toml", "my")


def test_roles_split_one_tour_into_its_sets():
    poses = [
        _pose(id="C1", role="calibration"),
        _pose(id="V1", role="validation", azimuth_deg=90),
        _pose(id="C2", role="calibration", inclination_deg=45),
    ]
    text = "poses = [\n" + ",\n".join(poses) + "\n]\n[design]\n"
    text += "samples = { calibration = 50, validation = 10 }\nsample_rate_hz = 100\n"
    ps = parse_pose_set(text, "t.toml", "t")
    assert ps.roles == ("calibration", "validation", "calibration")
    assert ps.role("calibration").ids == ("C1", "C2") and ps.role("validation").ids == ("V1",)
    assert ps.role("validation").samples == {"calibration": 50, "validation": 10}
    only = parse_pose_set("poses = [" + _pose(role="calibration") + "]", "c.toml", "c")
    with pytest.raises(PoseSetError, match=r"^c\.toml: no validation poses"):
        only.role("validation")


@pytest.mark.parametrize(
    ("design", "message"),
    [
        ("[design]\ncolour = 1", r"design.colour: unknown key"),
        ("[design]\nsamples = { calibration = 0 }", r"design.samples.calibration: expected a"),
        ("[design]\nsamples = { other = 5 }", r"design.samples.other: unknown role"),
        ("[design]\nsamples = 5", r"design.samples: expected a table"),
        ("[design]\nsample_rate_hz = -1", r"design.sample_rate_hz: expected a number in 0"),
        ("design = 3", r"design: expected a table"),
    ],
)
def test_a_malformed_design_table_is_refused(design, message):
    text = f"poses = [{_pose()}]\n{design}\n"
    if design.startswith("design ="):
        text = f"{design}\nposes = [{_pose()}]\n"
    with pytest.raises(PoseSetError, match=rf"^d.toml: {message}"):
        parse_pose_set(text, "d.toml", "d")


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


# the sets a calibration is fitted to (the intermediate check's set is for the check's
# model, which holds the standard's coefficients: test_the_check_set_below)
CALIBRATION_SETS = sorted(set(available_pose_sets()) - {"check"})


@pytest.mark.parametrize("name", CALIBRATION_SETS)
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

    p = load_pose_set(name, "calibration").as_array()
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


def test_the_check_set_sees_every_judged_term_within_two_minutes():
    from calib import check
    from calib.information import Noise
    from rig.config import StationConfig
    from rig.records.checks import limits
    from rig.stand.map import RS3, kinematics

    shipped = load_pose_set("check")
    assert shipped.roles is None and shipped.samples == {"calibration": 100}
    found = check.assess_check(shipped.as_array(), 100, Noise(), kinematics(RS3), 100.0)
    assert found.time.total_s < 60.0  # from home, in the file's order; homing aside
    se, lim = found.bound.se(), limits(StationConfig())
    for group in check.GROUPS:
        if group.key in lim:  # each judged term determined to a fifth of its limit
            assert se[group.rows].max() < lim[group.key] / 5, group.key
