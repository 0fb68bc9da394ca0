"""The stand's repeatability from a whole fit (calib.repeatability.stand_scatter), against
reversals captured on a stand of known repeatability with the probe's noise."""

import numpy as np
import pytest

from calib import frames, repeatability, seat
from calib.refine import PoseNoise
from calib.synthetic import draw_probe_truth
from procedures.posesets import load_pose_set

DIP, FIELD = 58.0, 52.0
# a qualification's captures: the default set and its first six again, both halves, the
# simulated probe's noise over 200 samples
POSES = load_pose_set("default").as_array()
POSES = np.vstack([POSES, POSES[:6]])
ACC, MAG = 0.5e-3 * 10000 / np.sqrt(200), 0.05 * 200 / np.sqrt(200)


def _reversal(rng, stand_deg):
    truth = draw_probe_truth(rng)
    halves = []
    for turn in (0.0, 180.0):
        moved = POSES + rng.normal(0.0, stand_deg, POSES.shape)
        r = frames.rotation_matrix(*moved.T) @ frames.rot_x(np.radians(turn))
        acc, mag = truth.raw(r[:, 2, :], np.einsum("nji,j->ni", r,
                                                   frames.reference_field(DIP, FIELD)))
        halves.append((acc + ACC * rng.standard_normal(acc.shape),
                       mag + MAG * rng.standard_normal(mag.shape)))
    acc, mag = np.vstack([h[0] for h in halves]), np.vstack([h[1] for h in halves])
    turned = np.repeat([False, True], len(POSES))
    noise = PoseNoise.of(2 * len(POSES), ACC, MAG, 0.003)
    rev = seat.roll_reversal(np.vstack([POSES, POSES]), acc, mag, turned, FIELD, noise)
    return rev, np.hstack([acc, mag]), noise


def test_the_stands_scatter_is_told_from_the_probes_noise_with_its_uncertainty():
    rng = np.random.default_rng(5)
    stand = np.array([0.003, 0.004, 0.002])
    reads, covered = [], 0
    for _ in range(3):
        rev, observed, noise = _reversal(rng, stand)
        found = repeatability.stand_scatter(rev.model, rev.theta, observed, noise,
                                            rev.refinement.free)
        assert found.poses == len(observed)
        assert np.all(found.interval_deg[:, 0] <= found.sigma_deg)
        assert np.all(found.sigma_deg <= found.interval_deg[:, 1])
        assert np.all(found.interval_deg[:, 1] <= found.upper_deg)
        covered += int(np.sum((found.interval_deg[:, 0] <= stand)
                              & (stand <= found.interval_deg[:, 1])))
        reads.append(found.sigma_deg)
    reads = np.array(reads)
    # inclination is seen by both sensors: to a few tenths of a mdeg; azimuth by the
    # magnetometer alone, along one direction per pose, whose noise is 7 mdeg: to ±2 mdeg
    assert np.mean(reads[:, 1]) == pytest.approx(0.004, abs=0.0008)
    assert np.mean(reads[:, 2]) == pytest.approx(0.002, abs=0.0008)
    assert found.se_deg[0] > found.se_deg[1]
    assert covered >= 5  # of 9 intervals of 68 %


def test_no_scatter_reads_as_none_within_its_bound():
    rng = np.random.default_rng(8)
    rev, observed, noise = _reversal(rng, np.zeros(3))
    found = repeatability.stand_scatter(rev.model, rev.theta, observed, noise,
                                        rev.refinement.free)
    # none is read as scatter beyond what its own uncertainty allows, and the bounds are
    # those of what the probe's noise can hide (azimuth the most, along one direction)
    assert np.all(found.sigma_deg <= 2.5 * found.se_deg)
    assert np.all(found.upper_deg < [0.006, 0.0025, 0.0025])
