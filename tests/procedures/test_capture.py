"""Settle and movement detection from the data itself."""

import numpy as np
import pytest

from procedures.capture import STILL_SIGMAS, stillness, window_stillness
from rig.devices import SampleBlock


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
