"""Settle and movement detection from the data itself."""

import contextlib
import dataclasses

import numpy as np
import pytest

from calib.frames import Pose
from procedures.capture import (
    STILL_SIGMAS,
    capture_pose,
    still_limit,
    stillness,
    window_stillness,
)
from rig import runner
from rig.clock import VirtualClock
from rig.config import StationConfig
from rig.devices import MoveReport, SampleBlock
from rig.records import RecordStore
from rig.runner import RunOptions


def _block(rng, n, drift_counts_per_sample=0.0, noise=5.0, start=0):
    k = np.arange(n, dtype=float)
    base = np.array([100.0, -2000.0, 9500.0, 5000.0, 300.0, 8000.0])
    data = base + noise * rng.normal(size=(n, 6)) + drift_counts_per_sample * k[:, None]
    return SampleBlock(
        counter=np.arange(start, start + n), acc=data[:, :3], mag=data[:, 3:],
        temperature_c=np.full(n, 25.0), host_time_s=k / 100, dropped=0,
    )


def test_a_still_probe_is_still():
    rng = np.random.default_rng(0)
    false_alarms = sum(
        not window_stillness(_block(rng, 100)).still for _ in range(500)
    )
    assert false_alarms <= 2  # 4σ on six channels: about one in 2500 windows


def test_a_short_window_of_a_still_probe_is_as_rarely_taken_for_moving():
    """The as-left's 10 samples: each half's error from its own 5 samples. Judged at 4σ
    as if those errors were exact, a still probe "moved" in 2 % of such windows."""
    rng = np.random.default_rng(3)
    false_alarms = sum(not window_stillness(_block(rng, 10)).still for _ in range(2000))
    assert false_alarms <= 5  # under 1 expected (6 channels at 6e-5 a window); 38 at a flat 4σ
    assert still_limit(8) > 7.5 and abs(still_limit(10_000) - STILL_SIGMAS) < 0.01


def test_a_bump_in_a_short_window_is_still_seen():
    rng = np.random.default_rng(4)
    block = _block(rng, 10)
    block.acc[5:, 2] += 40.0  # 4 mg in the window's second half: ~13 standard errors
    result = window_stillness(block)
    assert not result.still and result.worst_sigmas > result.limit_sigmas > STILL_SIGMAS
    assert "limit 7.6 σ" in result.moved()


def test_drift_is_seen_within_a_window():
    rng = np.random.default_rng(1)
    # 0.3 counts per sample: 15 counts between the halves' means, ~20 standard errors
    result = window_stillness(_block(rng, 100, drift_counts_per_sample=0.3))
    assert not result.still and result.worst_sigmas > STILL_SIGMAS


def test_two_settle_windows_that_disagree_are_not_still():
    rng = np.random.default_rng(2)
    a = _block(rng, 20)
    b = _block(rng, 20, start=20)
    moved = SampleBlock(b.counter, b.acc + np.array([0, 0, 20.0]), b.mag, b.temperature_c,
                        b.host_time_s, 0)  # 2 mg step on z: the stand was still ringing
    assert stillness(a, b).still
    assert not stillness(a, moved).still


@pytest.mark.parametrize("value", [12345.0, -7.0])
def test_a_constant_reading_is_still_not_a_division_by_zero(value):
    n = 40
    flat = SampleBlock(np.arange(n), np.full((n, 3), value), np.full((n, 3), value),
                       np.full(n, 25.0), np.arange(n) / 100, 0)
    assert window_stillness(flat).still


# ---------------------------------------------------------------- a pose, with scripted devices


class ScriptedStand:
    """A stand that is always where it was sent (each move 2 s of travel, 0.2 s more to be
    in position), on the station's clock."""

    def __init__(self, clock):
        self.clock, self.pose, self.last_move, self.moves = clock, Pose(0, 0, 0), None, 0

    def move_to(self, pose, cancel=None):
        self.clock.sleep(2.2)
        self.pose, self.moves = pose, self.moves + 1
        self.last_move = MoveReport(2.0, 0.2, 11)
        return pose

    def read_pose(self):
        return self.pose

    def stop(self):
        pass


class ScriptedProbe:
    """A probe whose windows are given in advance (each takes its samples' time)."""

    sample_rate_hz = 100

    def __init__(self, clock, windows):
        self.clock, self.windows = clock, list(windows)

    @contextlib.contextmanager
    def stream(self):
        yield self

    def read(self, n, timeout_s=None):
        self.clock.sleep(n / self.sample_rate_hz)
        block = self.windows.pop(0)
        assert len(block) + block.dropped == n
        return block


def _with_drops(block, dropped):
    keep = slice(dropped, None)
    return SampleBlock(block.counter[keep], block.acc[keep], block.mag[keep],
                       block.temperature_c[keep], block.host_time_s[keep], dropped)


def _capture_one(tmp_path, windows, stand_type=None, **capture):
    config = StationConfig()
    config = dataclasses.replace(config, capture=dataclasses.replace(config.capture, **capture))
    clock = VirtualClock()
    stand, probe = (stand_type or ScriptedStand)(clock), ScriptedProbe(clock, windows)
    out = {}

    def procedure(ctx):
        with ctx.step("capture") as step:
            out["row"], _ = capture_pose(ctx, step, "P1", Pose(10, 20, 30), 100)

    result = runner.run(procedure, RunOptions("capture"), config, clock, RecordStore(tmp_path),
                        stand=stand, probe=probe)
    return result, out.get("row"), probe, stand


def test_a_still_window_is_taken_at_once_without_a_settle_wait(tmp_path):
    rng = np.random.default_rng(3)
    result, row, probe, _ = _capture_one(tmp_path, [_block(rng, 100)])
    assert result.status == "pass" and row.samples == 100 and not probe.windows
    timing = result.record["timing_s"]
    assert timing["sampling"] == pytest.approx(1.0) and "settling" not in timing
    assert timing["moves"] == 2.0 and timing["in_position"] == pytest.approx(0.2)


def test_a_window_that_moved_waits_until_still_then_is_taken_again(tmp_path):
    rng = np.random.default_rng(4)
    moving = _block(rng, 100, drift_counts_per_sample=0.5)
    settle = [_block(rng, 20), _block(rng, 20)]  # two settle windows that agree
    still = _block(rng, 100)
    result, row, probe, stand = _capture_one(tmp_path, [moving, *settle, still])
    assert result.status == "pass" and not probe.windows and stand.moves == 1
    assert row.acc == pytest.approx(tuple(still.acc.mean(axis=0)))  # the still window's
    timing = result.record["timing_s"]
    assert timing["settling"] == pytest.approx(1.0 + 0.4)  # the moved window and the wait
    assert timing["sampling"] == pytest.approx(1.0)


def test_a_window_may_miss_a_few_samples_but_not_more(tmp_path):
    rng = np.random.default_rng(5)
    few = _with_drops(_block(rng, 100), 4)  # 4 % missing: within capture.max_drop_fraction
    result, row, _, _ = _capture_one(tmp_path, [few])
    assert result.status == "pass" and row.samples == 96
    many = [_with_drops(_block(rng, 100), 6), _with_drops(_block(rng, 100), 7)]
    result, row, _, stand = _capture_one(tmp_path, many)
    assert (result.status, row, stand.moves) == ("error", None, 2)  # retried once, then
    assert "7 of 100 samples dropped (more than 5%" in result.error


class RingingStand(ScriptedStand):
    """In position while it still rings: the read-back at that moment is 4 mdeg off where
    the stand comes to rest during the window (as the RS-3's encoder sees its ringing)."""

    def move_to(self, pose, cancel=None):
        super().move_to(pose, cancel)
        return Pose(pose.azimuth_deg + 0.004, pose.inclination_deg - 0.004, pose.toolface_deg)


def test_a_pose_is_recorded_where_the_stand_rested_during_its_window(tmp_path):
    windows = [_block(np.random.default_rng(6), 100)]
    result, row, _, _ = _capture_one(tmp_path, windows, RingingStand)
    assert result.status == "pass"
    assert row.readback == Pose(10, 20, 30)  # read after the window, not at in-position
