"""Pose-set design: the fast updates against direct ones, the insertion price, the
batched quadric margin, and a small design end to end."""

from dataclasses import replace

import numpy as np
import pytest

from calib import bench, design, ellipsoid, frames, information, tour
from tests.calib.design_sets import CALIBRATION

AX = tour.AxisKinematics(30.0, 60.0, 0.01, 0.2, continuous=True)
RS3 = tour.StandKinematics(AX, tour.AxisKinematics(30.0, 60.0, 0.01, 0.2, travel_deg=(-95, 95)), AX)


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
    # a budget it cannot meet is refused, naming the shortest (without validation poses:
    # the calibration poses alone take far more than 5 s, and their exchange is the same)
    with pytest.raises(design.BudgetError, match=r"fits 5 s .* shortest found takes \d+"):
        design.design(RS3, sampling, settings=replace(settings, validation_poses=0),
                      budget_s=5.0)
