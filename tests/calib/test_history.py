"""calib.history: a probe's hard iron against its calibration before, and the shift several
returning probes share — against synthetic truth."""

import numpy as np
import pytest

from calib import history


def test_the_hard_iron_is_the_bias_through_s_with_its_covariance():
    s = np.diag([0.02, 0.021, 0.019])  # µT per count
    b = np.array([100.0, -50.0, 25.0])  # counts
    cov = np.zeros((12, 12))
    cov[9:, 9:] = np.eye(3) * 4.0  # the bias to 2 counts
    h, c = history.hard_iron(s, b, cov)
    np.testing.assert_allclose(h, s @ b * 1e3)  # nT
    np.testing.assert_allclose(np.sqrt(np.diag(c)), np.diag(s) * 2.0 * 1e3, rtol=1e-6)


def test_a_shift_is_judged_in_units_of_both_calibrations_noise():
    then = (np.zeros(3), np.eye(3) * 9.0)  # 3 nT each
    same = history.shift((np.array([2.0, -3.0, 1.0]), np.eye(3) * 9.0), then, 1e-4)
    assert not same.significant and same.size_nt == pytest.approx(np.sqrt(14))
    moved = history.shift((np.array([300.0, 0.0, 0.0]), np.eye(3) * 9.0), then, 1e-4)
    assert moved.significant and moved.sigmas == pytest.approx(300 / np.sqrt(18))


def test_returning_probes_share_a_seat_field_but_not_their_own_changes():
    rng = np.random.default_rng(5)
    seat = np.array([200.0, -100.0, 150.0])
    noise = np.eye(3) * 16.0
    alike = [history.shift((seat + rng.normal(0, 4, 3), noise / 2), (np.zeros(3), noise / 2),
                           1e-3) for _ in range(3)]
    found = history.shared(alike, 1e-3)
    assert found is not None and found.probes == 3
    assert np.all(np.abs(np.array(found.mean_nt) - seat) < 4 * np.array(found.se_nt))
    # one probe's own iron changed, the others did not: nothing in common
    own = [history.shift((np.array([400.0, 0, 0]), noise / 2), (np.zeros(3), noise / 2), 1e-3),
           *(history.shift((rng.normal(0, 4, 3), noise / 2), (np.zeros(3), noise / 2), 1e-3)
             for _ in range(2))]
    assert history.shared(own, 1e-3) is None
    assert history.shared(alike[:1], 1e-3) is None  # one probe is no seat
