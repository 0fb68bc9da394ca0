"""Trapezoidal profiles: they end at rest on the target, never exceed speed or acceleration,
are continuous, and take the time the closed formula says."""

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from calib.tour import trapezoid_time_s
from rig.stand.motion import plan_move, plan_stop

positions = st.floats(-400_000, 400_000)
speeds = st.floats(100, 100_000)
accels = st.floats(100, 500_000)


def _samples(profile, n=400):
    t0, t1 = profile.t0, profile.end_time
    return [t0 + (t1 - t0) * i / n for i in range(n + 1)]


@given(positions, st.floats(-60_000, 60_000), positions, speeds, accels)
def test_profile_ends_at_rest_on_target_within_limits(p0, v0, target, speed, accel):
    profile = plan_move(10.0, p0, v0, target, speed, accel)
    assert profile.position(profile.end_time + 1) == pytest.approx(target, abs=1e-6)
    assert profile.velocity(profile.end_time + 1) == 0
    assert profile.position(10.0) == pytest.approx(p0, abs=1e-6)
    for s in profile.segments:
        assert s.a == 0 or abs(s.a) == pytest.approx(accel)  # cruise, or full acceleration
    top = max(abs(v0), speed)  # a move may start faster than a lowered maximum speed
    for t in _samples(profile):
        assert abs(profile.velocity(t)) <= top * (1 + 1e-9)
    # continuous in position and velocity from one segment to the next
    for a, b in zip(profile.segments, profile.segments[1:], strict=False):
        assert a.position(a.t1) == pytest.approx(b.p0, abs=1e-3)  # a thousandth of a count
        assert a.velocity(a.t1) == pytest.approx(b.v0, abs=1e-6 * top)


@given(positions, positions, speeds, accels)
def test_rest_to_rest_duration_is_the_trapezoid_formula(p0, target, speed, accel):
    profile = plan_move(0.0, p0, 0.0, target, speed, accel)
    assert profile.end_time == pytest.approx(trapezoid_time_s(target - p0, speed, accel), rel=1e-9)
    assert profile.distance == pytest.approx(abs(target - p0), rel=1e-9, abs=1e-9)


def test_trapezoid_time_cases():
    # RS-3 defaults: 30 °/s, 60 °/s²: 90° takes 90/30 + 30/60 = 3.5 s
    assert trapezoid_time_s(90_000, 30_000, 60_000) == pytest.approx(3.5)
    # a short move never reaches full speed: 2·√(d/a)
    assert trapezoid_time_s(6_000, 30_000, 60_000) == pytest.approx(2 * math.sqrt(0.1))
    assert trapezoid_time_s(0, 30_000, 60_000) == 0


def test_reversal_brakes_first_then_comes_back():
    # moving up at full speed, new target behind: decelerate, then go back
    profile = plan_move(0.0, 0.0, 30_000.0, -10_000.0, 30_000.0, 60_000.0)
    assert profile.velocity(0.1) > 0  # still braking
    assert profile.velocity(0.5) == pytest.approx(0, abs=1e-6)  # at rest after v/a = 0.5 s
    assert profile.position(0.5) == pytest.approx(7_500)  # v²/2a beyond the start
    assert max(profile.position(t) for t in _samples(profile)) <= 7_500 + 1e-6
    assert profile.position(profile.end_time) == pytest.approx(-10_000)
    assert len(profile.times_at(0.0)) == 2  # passes its start again on the way back


def test_stop_decelerates_at_the_acceleration():
    profile = plan_stop(5.0, 1_000.0, -30_000.0, 60_000.0)
    assert profile.end_time == pytest.approx(5.5)
    assert profile.end_position == pytest.approx(1_000 - 7_500)
    assert plan_stop(5.0, 1.0, 0.0, 60_000.0).segments == ()


def test_bad_limits_are_refused():
    with pytest.raises(ValueError, match="positive"):
        plan_move(0.0, 0.0, 0.0, 1.0, 0.0, 1.0)
