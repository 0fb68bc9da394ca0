"""Stand kinematics and tours: move times from the trapezoid, exact and heuristic orders."""

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calib import tour


def axis(continuous=True, travel=None, window=0.01, inpos=0.2):
    return tour.AxisKinematics(30.0, 60.0, window, inpos, continuous, travel)


RS3 = tour.StandKinematics(axis(), axis(False, (-95.0, 95.0)), axis())


def random_poses(rng, n):
    return np.column_stack(
        [rng.uniform(0, 360, n), rng.uniform(-90, 90, n), rng.uniform(0, 360, n)]
    )


def test_a_move_is_its_slowest_axis_then_in_position():
    m = tour.move_times([0, 0, 0], [90, 10, 350], RS3)
    assert m.travel_s == pytest.approx(3.5)  # 90° at 30°/s, 60°/s²
    # the window (10 mdeg) is entered sqrt(2·0.01/60) s before the end, then 200 ms inside
    assert m.done_s == pytest.approx(3.5 - math.sqrt(2 * 0.01 / 60) + 0.2)


def test_continuous_axes_go_the_shorter_way_and_limited_axes_do_not_wrap():
    assert tour.move_times([350, 0, 0], [10, 0, 0], RS3).travel_s == pytest.approx(
        tour.trapezoid_time_s(20, 30, 60)
    )
    assert tour.move_times([0, -80, 0], [0, 80, 0], RS3).travel_s == pytest.approx(
        tour.trapezoid_time_s(160, 30, 60)
    )


def test_no_move_still_waits_in_position_and_a_move_inside_the_window_too():
    assert tour.move_time_s([10, 20, 30], [10, 20, 30], RS3) == pytest.approx(0.2)
    # 5 mdeg: inside the window from the start; the in-position time counts from there
    assert tour.move_time_s([0, 0, 0], [0.005, 0, 0], RS3) == pytest.approx(0.2)


def test_tour_time_splits_into_travel_in_position_and_dwell():
    poses = np.array([[90, 0, 0], [90, 45, 0], [0, 45, 90]])
    t = tour.tour_time(poses, RS3, dwell_s=[0.5, 0.5, 0.1])
    assert t.travel_s == pytest.approx(3.5 + tour.trapezoid_time_s(45, 30, 60) + 3.5)
    assert t.dwell_s == pytest.approx(1.1)
    assert t.total_s == pytest.approx(t.travel_s + t.in_position_s + t.dwell_s)
    assert sum(t.moves) == pytest.approx(t.moves_s)
    # from elsewhere than home
    assert tour.tour_time(poses, RS3, start_deg=[90, 0, 0]).moves[0] == pytest.approx(0.2)


def test_reachable_respects_the_travel_of_limited_axes():
    kin = tour.StandKinematics(axis(), axis(False, (-45.0, 60.0)), axis())
    ok = kin.reachable([[0, -50, 0], [0, 60, 0], [0, 61, 0], [400, 0, -400]])
    assert ok.tolist() == [False, True, False, True]


@pytest.mark.parametrize("seed", range(4))
def test_the_exact_order_is_the_best_of_all_permutations(seed):
    rng = np.random.default_rng(seed)
    poses = random_poses(rng, 6)
    cost = tour.cost_matrix(poses, RS3, RS3.home_deg)
    brute = min(tour.path_cost(cost, o) for o in itertools.permutations(range(6)))
    best = tour.best_order(poses, RS3)
    assert best.exact
    assert sorted(best.order) == list(range(6))
    assert best.moves_s == pytest.approx(brute, rel=1e-12)
    assert tour.tour_time(poses[list(best.order)], RS3).moves_s == pytest.approx(brute)


@pytest.mark.parametrize("seed", range(3))
def test_the_local_search_is_within_a_percent_of_the_exact_order(seed):
    rng = np.random.default_rng(100 + seed)
    poses = random_poses(rng, 11)
    exact = tour.best_order(poses, RS3)
    heuristic = tour.best_order(poses, RS3, exact_max=0, restarts=8)
    assert not heuristic.exact and sorted(heuristic.order) == list(range(11))
    assert exact.moves_s <= heuristic.moves_s + 1e-9
    assert heuristic.moves_s <= 1.01 * exact.moves_s


@settings(max_examples=40, deadline=None)
@given(
    st.floats(0.0, 400.0),
    st.floats(1.0, 50.0),
    st.floats(1.0, 200.0),
    st.floats(0.0, 0.5),
)
def test_window_entry_is_where_the_trapezoid_is_within_the_window(d, speed, accel, window):
    """The entry time is when a rest-to-rest profile has ``window`` left to go."""
    total = tour.trapezoid_time_s(d, speed, accel)
    entry = float(tour._window_entry(np.array(d), speed, accel, window))
    assert 0.0 <= entry <= total + 1e-12
    if d <= window:
        assert entry == 0.0
        return
    # integrate the profile: position at the entry time is d − window
    t_acc = min(speed / accel, math.sqrt(d / accel))
    peak = accel * t_acc
    t_cruise = total - 2 * t_acc

    def position(t):
        if t <= t_acc:
            return 0.5 * accel * t * t
        if t <= t_acc + t_cruise:
            return 0.5 * accel * t_acc**2 + peak * (t - t_acc)
        r = total - t
        return d - 0.5 * accel * r * r

    assert position(entry) == pytest.approx(d - window, abs=1e-9 * max(1.0, d))
