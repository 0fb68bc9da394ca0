"""The information of a pose set and its Cramér–Rao bound, against the benchmark's
independent computation and against perturbed poses."""

import numpy as np
import pytest

from calib import bench, information
from calib.synthetic import ProbeTruth, SensorErrors
from tests.calib.design_sets import CALIBRATION, VALIDATION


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
