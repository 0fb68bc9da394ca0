"""Verification captures again a validation window noisier than the tour's others (a stand
still ringing, a knock) before it judges, and never a noise every window shares."""

import dataclasses
import importlib

import procedures
from procedures.capture import noisier_than_the_tour
from rig.captures import read_captures
from rig.config import CaptureConfig
from rig.runner import RunOptions
from tests.procedures.test_eol import _config

verify = importlib.import_module("procedures.verify")  # the module (the package names its step)

HEADER = ("pose,azimuth_deg,inclination_deg,toolface_deg,acc_x,acc_y,acc_z,mag_x,mag_y,mag_z,"
          "samples,acc_x_std,acc_y_std,acc_z_std,mag_x_std,mag_y_std,mag_z_std,"
          "acc_effective_samples,mag_effective_samples")


def _captures(tmp_path, acc_std):
    rows = [f"V{k:02d},{20 * k},{10 * k - 40},{30 * k},100,200,8000,300,-200,100,20,"
            f"{s},{s},{s},0.5,0.5,0.5,20,20" for k, s in enumerate(acc_std, start=1)]
    path = tmp_path / "validation.csv"
    path.write_text(HEADER + "\n" + "\n".join(rows) + "\n")
    return read_captures(path)


def test_only_a_window_noisier_than_the_tours_others_is_an_outlier(tmp_path):
    assert noisier_than_the_tour(_captures(tmp_path, [5, 5.5, 4.5, 5, 22, 5])) == {
        "V05"}
    assert noisier_than_the_tour(_captures(tmp_path, [9, 10, 11, 10, 9, 10])) == set()


def test_the_windows_the_rule_names_are_captured_again_and_judged(tmp_path, monkeypatch):
    # six validation samples leave U above a quarter of the INC limit at every pose: named
    # outliers (here: all) are captured again, twice at most, into files of the run
    config = dataclasses.replace(_config(tmp_path),
                                 capture=CaptureConfig(validation_samples_per_pose=6))
    monkeypatch.setattr(verify, "noisier_than_the_tour", lambda caps: set(caps.pose_ids))
    result = procedures.execute(RunOptions("eol"), config, sim=True)
    step = next(s for s in result.record["steps"] if s["name"] == "verify")
    again = step["data"]["recaptured"]
    assert len(again) == config.calibration.recaptures and all(again)
    for k, poses in enumerate(again, start=1):
        caps = read_captures(result.run_dir / verify.VALIDATION_RECAPTURES.format(k))
        assert list(caps.pose_ids) == poses and set(caps.samples) == {6}
    assert step["data"]["verdict"] == "too uncertain"  # six samples stay six samples


def test_a_noise_every_window_shares_is_not_captured_again(tmp_path):
    config = dataclasses.replace(_config(tmp_path),
                                 capture=CaptureConfig(validation_samples_per_pose=6))
    result = procedures.execute(RunOptions("eol"), config, sim=True)
    step = next(s for s in result.record["steps"] if s["name"] == "verify")
    assert step["data"]["verdict"] == "too uncertain"
    assert "recaptured" not in step["data"]
    assert not list(result.run_dir.glob("validation-recaptures-*.csv"))
