"""The temperature calibration benchmark scores what it claims (the figures come from
`rig calib bench --thermal`, not from here)."""

import numpy as np

from calib import thermal_bench as tb
from procedures.posesets import load_pose_set

VALIDATION = load_pose_set("default", "validation").as_array()


def test_the_bench_scores_each_method_against_the_truth():
    poses = load_pose_set("default", "calibration").as_array()
    s = tb.ThermalBenchSettings(probes=1, seed=3, plateaus_c=(0.0, 25.0, 60.0, 100.0),
                                score_step_c=25.0)
    r = tb.run_thermal(poses, VALIDATION, s)
    by = {m.method: m for m in r.methods}
    assert set(by) == set(tb.METHODS) and all(m.refused == 0 for m in r.methods)
    assert r.score_temperatures_c == (0.0, 25.0, 50.0, 75.0, 100.0)
    auto, flat, room = by["auto"], by["order-0"], by["room-temperature"]
    # the drift is there to be compensated: a room-temperature calibration is far off
    # over the range, the polynomials are not
    assert auto.max_inc_err_deg < 0.05 < room.max_inc_err_deg
    assert auto.max_az_err_deg < room.max_az_err_deg and auto.max_az_err_deg < flat.max_az_err_deg
    assert auto.within_iscwsa_fraction["all"] == 1.0 and room.within_iscwsa_fraction["all"] == 0
    assert sum(r.orders.values()) == 1 and max(r.orders) >= 1
    doc = r.to_dict()
    assert doc["iscwsa_1sigma"]["mag_bias_nt"] == 70.0 and len(doc["methods"]) == 3
    assert np.isfinite(auto.max_acc_bias_m_per_s2) and auto.max_acc_bias_m_per_s2 < 0.004
    # verified as the station would (at 5 and 80 °C): the polynomials pass and are within
    # the limits in truth; the others are refused
    assert (auto.accepted, auto.accepted_outside_limits, auto.refused_within_limits) == (1, 0, 0)
    assert room.refused_by_verification == 1 and flat.refused_by_verification == 1
    assert doc["probes"][0]["auto"] == {"accepted": True, "within_limits": True}


def test_a_probe_accepted_outside_the_limits_is_counted():
    # verified at room temperature only, a room-temperature calibration passes: accepted
    # although outside the limits over the range — what the count is there to catch
    poses = load_pose_set("default", "calibration").as_array()
    s = tb.ThermalBenchSettings(probes=1, seed=3, plateaus_c=(0.0, 25.0, 60.0, 100.0),
                                score_step_c=25.0, validation_c=(25.0,))
    at_room = tb.run_thermal(poses, VALIDATION, s)
    room = next(m for m in at_room.methods if m.method == "room-temperature")
    assert (room.accepted, room.accepted_outside_limits) == (1, 1)
    assert at_room.outcomes[0]["room-temperature"] == {"accepted": True, "within_limits": False}
