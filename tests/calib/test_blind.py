"""Blind directions against the verification's own formulas."""

import numpy as np
import pytest

from calib import blind, frames, information, qc
from tests.calib.design_sets import VALIDATION


def test_a_validation_set_of_level_poses_is_blind():
    level = np.array([[a, 0.0, 0.0] for a in range(0, 360, 45)])
    report = blind.blind_directions(level)
    assert "inc" in report.blind and report.outputs["inc"].unbounded
    # and the direction it names is one that no validation measurement sees
    rows, _ = blind.validation_rows(level, information.Noise(), qc.Limits())
    assert np.abs(rows @ report.outputs["inc"].error).max() < 1e-9


def test_the_worst_blind_error_passes_verification_and_is_that_large_where_it_says():
    """Apply the error the analysis reports to an ideal probe (scaled small, so the
    linearisation holds) and check it with the verification's own formulas."""
    noise, limits = information.Noise(), qc.Limits()
    report = blind.blind_directions(VALIDATION, noise, limits)
    assert not report.blind
    eps = 1e-3
    for name in ("inc", "az", "dip"):
        out = report.outputs[name]
        assert out.ratio > 1.0  # eight poses never pin every error down to their own values
        d = eps * out.error

        def errors(poses, d=d):
            p = np.asarray(poses, float).reshape(-1, 3)
            g_raw = frames.gravity_vector(*p.T)
            b_raw = frames.field_vector(*p.T, noise.dip_deg)
            g = (g_raw - d[9:12]) @ (np.eye(3) + d[0:9].reshape(3, 3)).T
            b = (b_raw - d[21:24]) @ (np.eye(3) + d[12:21].reshape(3, 3)).T
            qc_limits = qc.Limits(azimuth_max_inclination_deg=limits.azimuth_max_inclination_deg)
            rot = frames.rotation_matrix(*p.T)
            e = qc.pose_errors(g, b, rot, noise.dip_deg + d[26], 1.0, qc_limits)
            return {
                "inc": e.inc_err_deg - d[25],
                "tf": e.tf_err_deg,
                "az": e.az_err_deg - d[24],
                "gravity": e.gravity_err_g,
                "field": e.field_err,
                "dip": e.dip_err_deg,
            }

        at_validation = errors(VALIDATION)
        for k, values in at_validation.items():
            v = values[~np.isnan(values)]
            assert np.all(np.abs(v) <= eps * information.limit_of(limits, k) * 1.01), (name, k)
        # the fit's own offsets and dip are not in the probe: its errors are against the truth
        there = errors(out.pose_deg)[name] + {"inc": d[25], "az": d[24], "dip": d[26]}[name]
        assert abs(float(there[0])) == pytest.approx(eps * out.worst, rel=0.02), name
