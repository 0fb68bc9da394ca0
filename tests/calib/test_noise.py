"""The noise of a capture as it is: standard errors from the samples' autocorrelation,
and the axes that are not sensors, against synthetic samples of known structure."""

import numpy as np
import pytest

from calib import bench, fault_campaign, faults, noise
from calib.errors import MisfitError, SensorAxisError
from calib.fit import fit
from calib.synthetic import draw_probe_truth

SETTINGS = bench.BenchSettings(stand_repeatability_deg=0.003)


def _ar1(rng, n, phi, shape):
    e = rng.normal(size=(n, *shape))
    x = np.empty_like(e)
    x[0] = e[0]
    for k in range(1, n):
        x[k] = phi * x[k - 1] + np.sqrt(1 - phi**2) * e[k]
    return x


def test_independent_samples_keep_sigma_over_root_n(rng):
    x = rng.normal(0.0, 3.0, (2000, 50, 3))
    f = np.array([noise.variance_factor(w) for w in x])
    assert np.mean(f == 1.0) > 0.95  # no correlation found in almost every window
    w = noise.window_noise(x[0])
    assert w.se == pytest.approx(x[0].std(axis=0, ddof=1) / np.sqrt(50), rel=1e-9)


def test_correlated_samples_give_the_true_scatter_of_the_mean(rng):
    phi, n = np.exp(-1 / 5), 50
    x = _ar1(rng, n, phi, (3000, 3))  # (n, windows, axes)
    means = x.mean(axis=0)
    truth = means.std()  # the scatter of the window means
    independent = np.mean(x.std(axis=0, ddof=1)) / np.sqrt(n)
    assert truth > 2.5 * independent  # what σ/√n would have claimed
    se = np.array([noise.window_noise(x[:, k, :], group=3).se for k in range(3000)])
    z = means / se
    assert 0.8 < np.mean(z**2) < 1.5  # within what one window can tell of its own noise
    assert noise.ar1_variance_factor(phi, n) == pytest.approx(
        np.var(_ar1(rng, n, phi, (20000,)).mean(axis=0)) * n, rel=0.05)


def test_pooled_effective_samples_use_the_tour_and_keep_an_odd_pose():
    eff = np.array([5.0, 6.0, 4.0, 5.5, 1.5])
    pooled = noise.pooled_effective_samples(eff, 50)
    assert np.allclose(pooled[:4], pooled[0]) and pooled[4] < pooled[0]
    assert noise.pooled_effective_samples(np.full(4, 50.0), 50) == pytest.approx(50.0)
    # a correlated window's error is widened for the few values it rests on
    assert noise.mean_standard_error(10.0, 50, 5.0) > 10.0 / np.sqrt(5.0)
    assert noise.mean_standard_error(10.0, 50, 50.0) == pytest.approx(10.0 / np.sqrt(50))


def _std(n=10, acc=5.0, mag=10.0):
    return np.full((n, 3), acc), np.full((n, 3), mag)


def test_axis_faults_name_a_stuck_a_clipped_and_a_noisy_axis(rng):
    acc_std, mag_std = _std()
    acc, mag = rng.normal(0, 5000, (10, 3)), rng.normal(0, 5000, (10, 3))
    assert noise.axis_faults(acc_std, mag_std, acc, mag) == ()
    stuck = mag_std.copy()
    stuck[:, 1] = 0.0
    (f,) = noise.axis_faults(acc_std, stuck, acc, mag)
    assert (f.sensor, f.axis, f.kind, len(f.rows)) == ("magnetometer", "y", "stuck", 10)
    clipped, top = acc_std.copy(), acc.copy()
    top[[2, 5], 2] = acc[:, 2].max() + 100.0
    clipped[[2, 5], 2] = 0.0
    (f,) = noise.axis_faults(clipped, mag_std, top, mag)
    assert (f.kind, f.axis, f.rows) == ("clipped", "z", (2, 5))
    noisy = mag_std.copy()
    noisy[:, 0] *= 10.0
    (f,) = noise.axis_faults(acc_std, noisy, acc, mag)
    assert (f.kind, f.axis, f.reference) == ("noisy", "x", "the other axes")
    assert f.ratio == pytest.approx(10.0)
    # all three axes noisy alike: only the expected noise tells
    assert noise.axis_faults(acc_std, mag_std * 10, acc, mag) == ()
    (f, *_) = noise.axis_faults(acc_std, mag_std * 10, acc, mag, (None, 10.0))
    assert f.reference == "its expected noise"
    # 2.5× is a sensor's axes differing, not a fault
    noisy[:, 0] = 25.0
    assert noise.axis_faults(acc_std, noisy, acc, mag) == ()


def test_an_axis_that_holds_its_last_reading_over_some_poses_is_stuck_there(rng):
    acc_std, mag_std = _std()
    acc, mag = rng.normal(0, 5000, (10, 3)), rng.normal(0, 5000, (10, 3))
    held, still = mag.copy(), mag_std.copy()
    held[3, 1] = np.median(mag[:, 1])  # not at either end of the axis' readings
    held[4:7, 1] = held[3, 1] + 3.0  # the last sample of pose 4, within its noise
    still[4:7, 1] = 0.0
    (f,) = noise.axis_faults(acc_std, still, acc, held)
    assert (f.kind, f.axis, f.rows) == ("stuck", "y", (4, 5, 6))
    assert "held" in f.reference
    # in another capture order the same rows are no run: still no noise, not at a rail
    order = np.array([0, 4, 1, 5, 2, 6, 3, 7, 8, 9])
    (f,) = noise.axis_faults(acc_std, still, acc, held, order=order)
    assert (f.kind, f.rows) == ("stuck", (4, 5, 6)) and "held" not in f.reference
    # a clipped axis at its rail is clipped, not stuck
    top = mag.copy()
    rail = mag[:, 2].max() + 100.0
    top[[2, 8], 2] = rail
    clipped = mag_std.copy()
    clipped[[2, 8], 2] = 0.0
    (f,) = noise.axis_faults(acc_std, clipped, acc, top)
    assert f.kind == "clipped"
    # a quiet axis (well under a count) may round to no noise at a pose: nothing is wrong
    quiet = mag_std.copy()
    quiet[:, 0] = 0.3
    quiet[5, 0] = 0.0
    assert noise.axis_faults(acc_std, quiet, acc, mag) == ()


@pytest.mark.parametrize(("kind", "axis", "size", "cause", "words"), [
    ("stuck", "mag_y", 0.0, "stuck axis", "magnetometer y axis is stuck"),
    ("clipped", "mag_x", 0.0, "clipped axis", "magnetometer x axis is clipped at a rail"),
    ("noisy", "mag_z", 10.0, "noisy axis", "magnetometer z axis is 9"),
    ("noisy", "acc_x", 10.0, "noisy axis", "accelerometer x axis is 9"),
])
def test_the_fit_refuses_a_faulty_axis_by_name(rng, poses, kind, axis, size, cause, words):
    truth = draw_probe_truth(rng)
    cap = faults.faulty_capture(truth, poses, faults.Fault(kind, size, axis), SETTINGS, rng)
    with pytest.raises(SensorAxisError) as e:
        fit(cap.readback_deg, cap.acc, cap.mag,
            **bench.fit_options(SETTINGS, len(poses)) | fault_campaign.noise_options(cap))
    assert e.value.cause == cause and words in str(e.value)
    assert e.value.poses and "1967" not in str(e.value)
    assert e.value.to_dict()["action"].startswith("set the probe aside")


def test_a_warming_probe_is_refused_naming_the_temperature(rng):
    from procedures.posesets import load_pose_set

    # the shipped default set at the simulated probe's noise over 50 samples per pose
    poses = load_pose_set("default", "calibration").as_array()
    settings = bench.BenchSettings(stand_repeatability_deg=0.003, acc_noise_g=0.5e-3 / 50**0.5,
                                   mag_noise_fraction=0.05 / 52 / 50**0.5)
    named = refused = 0
    for _ in range(6):
        truth = draw_probe_truth(rng)
        cap = faults.faulty_capture(truth, poses, faults.Fault("temperature", 5.0), settings,
                                    rng)
        try:
            fit(cap.readback_deg, cap.acc, cap.mag,
                **bench.fit_options(settings, len(poses)) | fault_campaign.noise_options(cap))
        except MisfitError as exc:
            assert exc.poses
            refused += 1
            named += exc.cause == "temperature" and "5.00 °C" in str(exc)
    assert refused >= 3 and named == refused
