"""Pose-set design: the information and its bound against the benchmark's independent
computation, the fast updates against direct ones, blind directions against the
verification's own formulas, and a small design end to end."""

import numpy as np
import pytest

from calib import bench, blind, design, ellipsoid, frames, information, qc, tour
from calib.synthetic import ProbeTruth, SensorErrors

AX = tour.AxisKinematics(30.0, 60.0, 0.01, 0.2, continuous=True)
RS3 = tour.StandKinematics(AX, tour.AxisKinematics(30.0, 60.0, 0.01, 0.2, travel_deg=(-95, 95)), AX)

# a spread of poses: four inclination rings, azimuth and toolface stepping
CALIBRATION = np.array(
    [[a, i, (a + 45 * k) % 360] for k, (i, a) in enumerate(
        (i, a) for i in (-60, -20, 20, 60) for a in range(0, 360, 60))],
    float,
)  # fmt: skip
VALIDATION = np.array(
    [
        [0, 0, 0], [315, -10, 315], [90, -60, 0], [200, -75, 280],
        [300, 40, 60], [180, 60, 0], [45, 10, 45], [135, 75, 200],
    ],
    float,
)  # fmt: skip


def ideal_probe():
    zero = SensorErrors((0, 0, 0), (0, 0, 0), (0, 0, 0), (0, 0, 0))
    return ProbeTruth(zero, zero)


def test_the_bound_is_the_benchmarks_bound_for_an_ideal_probe():
    """Two computations of the Cramér–Rao bound — this one analytic at a nominal probe in
    normalised units, the benchmark's by finite differences in counts — must agree (both
    with the dip and the stand's offsets estimated, as the fit does)."""
    settings = bench.BenchSettings()
    noise = information.Noise(
        acc_g=settings.acc_noise_g,
        mag_ut=settings.mag_noise_fraction * settings.total_field_ut,
        stand_deg=0.0,
        dip_deg=settings.dip_deg,
        total_field_ut=settings.total_field_ut,
    )
    where = bench.validation_grid()[::37]
    sigma, singular = information.output_sigma(
        CALIBRATION, 1, where, noise, information.JointModel(dip=True, stand_offsets=True)
    )
    var_inc, var_az = bench.cramer_rao(ideal_probe(), CALIBRATION, where, settings)
    assert not singular
    np.testing.assert_allclose(sigma[:, 0] ** 2, var_inc, rtol=1e-4)
    keep = ~np.isnan(sigma[:, 2])
    np.testing.assert_allclose(sigma[keep, 2] ** 2, var_az[keep], rtol=1e-4)


def test_more_samples_and_more_parameters_move_the_bound_the_right_way():
    noise, grid = information.Noise(stand_deg=0.0), information.weighted_grid(30.0, 15.0, 45.0)
    model = information.JointModel()

    def inc_rms(poses, samples, noise=noise, model=model):
        return information.crb(poses, samples, noise, model, grid=grid).outputs["inc"].rms

    many = inc_rms(CALIBRATION, 100)
    assert many == pytest.approx(inc_rms(CALIBRATION, 25) / 2, rel=1e-6)  # 1/√samples
    assert inc_rms(CALIBRATION, 100, information.Noise()) > many  # the stand's repeatability
    # estimating the stand's offsets costs information
    assert inc_rms(CALIBRATION, 100, model=information.JointModel(stand_offsets=False)) < many
    flat = CALIBRATION.copy()
    flat[:, 1] = 0.0  # level poses only: gravity never leaves the probe's y–z plane
    assert information.crb(flat, 100, noise, grid=grid).rank_deficient


def test_the_stand_repeatability_term_is_the_covariance_of_perturbed_poses():
    rng = np.random.default_rng(3)
    poses = VALIDATION[:3]
    sigma_deg = 0.5
    noise = information.Noise(acc_g=0.0, mag_ut=0.0, stand_deg=sigma_deg)
    model_cov = information.reading_covariance(poses, 1, noise)
    for k, pose in enumerate(poses):
        shaken = pose + rng.normal(0.0, sigma_deg, (20_000, 3))
        readings = information._readings(shaken, noise)
        observed = np.cov(readings.T)
        assert np.abs(observed - model_cov[k]).max() < 0.03 * np.abs(model_cov[k]).max()


@pytest.mark.parametrize("criterion", ["i", "d"])
def test_rank_updates_score_every_candidate_as_a_direct_computation_does(criterion):
    rng = np.random.default_rng(1)
    noise, model = information.Noise(), information.JointModel()
    cand = bench.random_poses(rng, 30)
    u = information.whitened_jacobians(cand, 50, noise, model)
    m = (
        information.criterion_matrix(noise, model, information.Targets())
        if criterion == "i"
        else None
    )
    problem = design._Problem(u, m, np.ones(30, bool), 1.0)
    info = information.information(CALIBRATION, 50, noise, model)
    fast = problem.added(info)
    direct = [problem.value(info + u[c] @ u[c].T) for c in range(30)]
    np.testing.assert_allclose(fast, direct, rtol=1e-7)


def test_the_insertion_price_is_the_best_place_in_the_tour():
    rng = np.random.default_rng(2)
    cand = bench.random_poses(rng, 12)
    costs = design._MoveCosts(cand, RS3)
    dwell = np.linspace(0.1, 0.5, 12)
    state = design._TourState(costs, dwell, [3, 7, 1, 9])
    price = state.insertion_s()
    for c in (0, 5, 11):
        paths = [[*state.path[:k], c, *state.path[k:]] for k in range(len(state.path) + 1)]
        best = min(tour.tour_time(cand[p], RS3, dwell[p]).total_s for p in paths)
        assert state.time_s + price[c] == pytest.approx(best)


def test_the_batched_quadric_margin_is_the_ellipsoid_fits():
    rng = np.random.default_rng(5)
    sets = np.stack([frames.gravity_vector(*bench.random_poses(rng, 10).T) for _ in range(5)])
    # two circles (two inclinations, toolface turning) lie on a second quadric
    circles = [[0.0, i, t] for i in (-30.0, 40.0) for t in range(0, 360, 72)]
    sets[0] = frames.gravity_vector(*np.array(circles).T)
    margins = design.quadric_margin(sets)
    assert margins[0] < 1e-6
    for k in range(1, 5):
        geometry = ellipsoid.fit_ellipsoid(sets[k], "s").geometry
        assert margins[k] == pytest.approx(geometry.quadric_margin, rel=1e-9)


def test_a_validation_set_of_level_poses_is_blind():
    level = np.array([[a, 0.0, 0.0] for a in range(0, 360, 45)])
    report = blind.blind_directions(level)
    assert "inc" in report.blind and report.outputs["inc"].unbounded
    # and the direction it names is one that no validation measurement sees
    rows, _ = blind.validation_rows(level, information.Noise(), qc.Limits())
    assert np.abs(rows @ report.outputs["inc"].error).max() < 1e-9


def test_the_worst_blind_error_passes_verification_and_is_that_large_where_it_says():
    """Apply the error the analysis reports to an ideal probe (scaled small, so the
    linearisation holds) and check it with the verification's own formulas."""
    noise, limits = information.Noise(), qc.Limits()
    report = blind.blind_directions(VALIDATION, noise, limits)
    assert not report.blind
    eps = 1e-3
    for name in ("inc", "az", "dip"):
        out = report.outputs[name]
        assert out.ratio > 1.0  # eight poses never pin every error down to their own values
        d = eps * out.error

        def errors(poses, d=d):
            p = np.asarray(poses, float).reshape(-1, 3)
            g_raw = frames.gravity_vector(*p.T)
            b_raw = frames.field_vector(*p.T, noise.dip_deg)
            g = (g_raw - d[9:12]) @ (np.eye(3) + d[0:9].reshape(3, 3)).T
            b = (b_raw - d[21:24]) @ (np.eye(3) + d[12:21].reshape(3, 3)).T
            qc_limits = qc.Limits(azimuth_max_inclination_deg=limits.azimuth_max_inclination_deg)
            rot = frames.rotation_matrix(*p.T)
            e = qc.pose_errors(g, b, rot, noise.dip_deg + d[26], 1.0, qc_limits)
            return {
                "inc": e.inc_err_deg - d[25],
                "tf": e.tf_err_deg,
                "az": e.az_err_deg - d[24],
                "gravity": e.gravity_err_g,
                "field": e.field_err,
                "dip": e.dip_err_deg,
            }

        at_validation = errors(VALIDATION)
        for k, values in at_validation.items():
            v = values[~np.isnan(values)]
            assert np.all(np.abs(v) <= eps * information.limit_of(limits, k) * 1.01), (name, k)
        # the fit's own offsets and dip are not in the probe: its errors are against the truth
        there = errors(out.pose_deg)[name] + {"inc": d[25], "az": d[24], "dip": d[26]}[name]
        assert abs(float(there[0])) == pytest.approx(eps * out.worst, rel=0.02), name


def test_a_small_design_end_to_end():
    sampling = design.Sampling(calibration=50, validation=10)
    settings = design.DesignSettings(
        calibration_poses=8,
        validation_poses=6,
        step_az_deg=60.0,
        step_inc_deg=30.0,
        step_tf_deg=90.0,
        starts=2,
        time_weights=(1.0, 3.0),
    )
    a = design.design(RS3, sampling, settings=settings)
    assert a.roles.count("calibration") == 8 and a.roles.count("validation") == 6
    assert RS3.reachable(a.poses_deg).all()
    cal, val = a.poses_deg[a.indices("calibration")], a.poses_deg[a.indices("validation")]
    apart = information.orientation_distance_deg(val[:, None, :], cal[None, :, :])
    assert apart.min() >= settings.min_separation_deg - 1e-9
    assert not a.crb.rank_deficient and a.blind is not None and not a.blind.blind
    for vectors in (frames.gravity_vector(*cal.T), frames.field_vector(*cal.T, 58.0)):
        assert design.quadric_margin(vectors[None])[0] >= design.MIN_QUADRIC_MARGIN
    # visited in the least-time order, and the time is the tour's
    dwell = [sampling.dwell_s(r) for r in a.roles]
    assert a.time == tour.tour_time(a.poses_deg, RS3, dwell)
    assert a.best.exact and a.time.moves_s == pytest.approx(a.best.moves_s)
    # a budget it cannot meet is refused, naming the shortest
    with pytest.raises(design.BudgetError, match=r"fits 5 s .* shortest found takes \d+"):
        design.design(RS3, sampling, settings=settings, budget_s=5.0)
