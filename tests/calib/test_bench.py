import dataclasses

import numpy as np
import pytest

from calib import bench
from calib.synthetic import draw_probe_truth


def test_small_bench_reports_both_methods(poses):
    seen = []
    result = bench.run(
        poses, bench.BenchSettings(probes=2, seed=1), progress=lambda k, n: seen.append((k, n))
    )
    assert seen == [(1, 2), (2, 2)]
    two, paper = result.methods
    assert (two.method, paper.method) == ("two-stage", "paper")
    assert max(two.noise_free_max_deg.values()) < 1e-6
    assert two.refused == paper.refused == 0
    assert 0.0 < two.crb_inc_rms_deg < two.crb_az_rms_deg
    assert two.az.rms > 0 and paper.az.rms > two.az.rms
    doc = result.to_dict()
    assert doc["calibration_poses"] == 24 and doc["validation_poses"] == len(
        bench.validation_grid()
    )
    assert doc["methods"][0]["az_rms_over_crb"] == pytest.approx(two.az_ratio)


def test_bound_scales_with_the_noise(poses, rng):
    truth = draw_probe_truth(rng)
    grid = bench.validation_grid()[::50]
    s = bench.BenchSettings()
    vi, va = bench.cramer_rao(truth, poses, grid, s)
    loud = dataclasses.replace(
        s, acc_noise_g=2 * s.acc_noise_g, mag_noise_fraction=2 * s.mag_noise_fraction
    )
    vi2, va2 = bench.cramer_rao(truth, poses, grid, loud)
    np.testing.assert_allclose(vi2, 4 * vi, rtol=1e-6)
    np.testing.assert_allclose(va2, 4 * va, rtol=1e-6)
    # more poses, more information: the bound drops
    vi_more, _ = bench.cramer_rao(truth, np.vstack([poses, bench.random_poses(rng, 24)]), grid, s)
    assert np.mean(vi_more) < np.mean(vi)


def test_validation_grid_avoids_the_calibration_poses(poses):
    grid = bench.validation_grid()
    d = np.abs(grid[:, None, :] - poses[None, :, :]).max(axis=2)
    assert d.min() > 1.0
