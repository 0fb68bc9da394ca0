"""The qualification benchmarks (`rig qualify bench`): on the simulated bench, for each seat
tilt, an EOL of a probe in the tilted seat, the station's qualification with its master
probe, and the same EOL again — the recovered tilt against the simulator's, each EOL's
accuracy against the probe's housing, and the stand time; and (``--stand N``) N
qualifications of one ideal stand: its repeatability as each reads it, with its stated
uncertainty, and its geometry terms against their truth (zero) in units of their
standard errors.

The accuracy against the housing is what the probe does in the field: its coefficients
(coefficients.json) applied to what its sensors would read at 1728 housing orientations
(calib.seat.DRIFT_POSES_DEG, noise-free, from the simulated probe's true errors), the
INC, TF and AZ errors against those orientations. Before the qualification the seat's
tilt is in the coefficients; after it, only the calibration's own error is.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from calib import frames, qc
from calib.frames import rotvec_matrix
from calib.model import ProbeCoefficients
from calib.quantities import ANGLES
from calib.seat import DRIFT_POSES_DEG, swing_twist
from calib.synthetic import ProbeTruth, draw_probe_truth
from procedures import execute
from rig.config import SimConfig, SimStandConfig, StationConfig
from rig.errors import RigError
from rig.prompts import Prompts
from rig.runner import RunOptions, RunResult
from rig.sim.operator import SimOperator

DIP_DEG, TOTAL_FIELD_UT = 58.0, 52.0  # the simulated site (rig.sim.world.EarthField)
AXES = ("azimuth", "inclination", "toolface")


def housing_accuracy(
    coefficients: ProbeCoefficients, truth: ProbeTruth, poses_deg: np.ndarray = DRIFT_POSES_DEG
) -> dict[str, float]:
    """The largest INC, TF and AZ errors of these coefficients on the probe ``truth``,
    against its housing's orientations ``poses_deg`` (TF and AZ up to |INC| 80°)."""
    r = frames.rotation_matrix(*np.asarray(poses_deg, float).T)
    acc, mag = truth.raw(
        r[:, 2, :], np.einsum("nji,j->ni", r, frames.reference_field(DIP_DEG, TOTAL_FIELD_UT))
    )
    e = qc.pose_errors(
        coefficients.accelerometer.apply(acc), coefficients.magnetometer.apply(mag), r,
        coefficients.reference.dip_deg, coefficients.reference.total_field_ut or 1.0,
    )
    return {q.max_key: float(np.nanmax(np.abs(getattr(e, q.error_field)))) for q in ANGLES}


def _run(procedure: str, config: StationConfig) -> RunResult:
    prompts = Prompts()
    SimOperator(prompts)  # answers at once; the bench turns the probe when asked to
    result = execute(RunOptions(procedure), config, sim=True, prompts=prompts)
    if result.status != "pass":
        raise RigError(f"{procedure} on the simulated bench: {result.status}: "
                       f"{result.record['summary'].get('reason')}")
    return result


def _eol(config: StationConfig) -> dict[str, Any]:
    result = _run("eol", config)
    doc = (result.run_dir / "coefficients.json").read_text(encoding="utf-8")
    serial = config.sim.probe.serial
    truth = draw_probe_truth(np.random.default_rng(int(serial[3:])))
    return housing_accuracy(ProbeCoefficients.from_json(doc), truth) | {
        "stand_time_s": result.record["summary"]["cycle_time_s"],
        "run_id": result.run_id,
    }


def run_bench(tilts_deg: list[float], seed: int = 0) -> list[dict[str, Any]]:
    """One row per seat tilt (degrees, pointing a random way across the tool axis)."""
    rng = np.random.default_rng(seed)
    rows = []
    for k, tilt in enumerate(tilts_deg):
        heading = rng.uniform(0.0, 2.0 * math.pi)
        ty, tz = tilt * math.cos(heading), tilt * math.sin(heading)
        with tempfile.TemporaryDirectory() as tmp:
            config = StationConfig(
                name="qualify-bench",
                records_dir=Path(tmp) / "runs",
                sim=dataclasses.replace(
                    SimConfig(time_scale=0.0),
                    stand=SimStandConfig(mount_tilt_y_deg=ty, mount_tilt_z_deg=tz,
                                         seed=seed * 1000 + k),
                ),
            )
            before = _eol(config)
            qualified = _run("qualify", config)
            after = _eol(config)
        seat = qualified.record["summary"]["qualification"]
        doc_seat = next(s for s in qualified.record["steps"] if s["name"] == "qualify")
        measured = {m["name"]: m["value"] for m in doc_seat["measurements"]}
        # the simulator's mount (rig.sim.stand: a rotation vector), as a tilt
        true_tilt, _ = swing_twist(rotvec_matrix(np.radians([0.0, ty, tz])))
        recovered = np.radians(seat["seat_tilt_deg"])
        rows.append({
            "tilt_deg": tilt,
            "true_tilt_deg": np.degrees(true_tilt).tolist(),
            "recovered_tilt_deg": np.degrees(recovered).tolist(),
            "recovered_deg": float(np.degrees(np.linalg.norm(recovered))),
            "tilt_error_deg": float(np.degrees(np.linalg.norm(recovered - true_tilt))),
            "tilt_se_deg": measured["seat_tilt_se_deg"],
            "turn_deg": measured["turn_deg"],
            "qualify_stand_time_s": qualified.record["summary"]["cycle_time_s"],
            "eol_stand_time_s": after["stand_time_s"],
            "before": before,
            "after": after,
        })
    return rows



def run_stand_bench(qualifications: int, seed: int = 0) -> dict[str, Any]:
    """``qualifications`` qualifications of one ideal simulated stand (no seat tilt, no
    geometry error, the simulator's repeatability per move) with fresh draws each: per
    axis the repeatability each read with its standard uncertainty, and each geometry
    term in units of its standard error (the truth is zero) — how often within 1σ and 2σ.

    Each qualification has a master probe of its own (serial PR-9nnnnn): the simulated
    probe draws its errors and its noise from its serial (and boot count), so one master
    on a fresh simulator repeats one noise realisation, and the spread of its
    qualifications would be the stand's draws alone."""
    true_mdeg = SimStandConfig().repeatability_mdeg
    reads: list[dict[str, Any]] = []
    for k in range(qualifications):
        with tempfile.TemporaryDirectory() as tmp:
            base = StationConfig()
            config = StationConfig(
                name="stand-bench", records_dir=Path(tmp) / "runs",
                qualification=dataclasses.replace(
                    base.qualification, master_serial=f"PR-{900000 + seed * 1000 + k:06d}"),
                sim=dataclasses.replace(SimConfig(time_scale=0.0),
                                        stand=SimStandConfig(seed=seed * 1000 + k)),
            )
            result = _run("qualify", config)
            doc = json.loads((result.run_dir / "qualification.json").read_text("utf-8"))
        stand = doc["stand"]
        g, se = stand["geometry"], stand["geometry_se"]
        z = {
            "inclination_axis_tilt": g["inclination_axis_tilt_deg"]
            / se["inclination_axis_tilt_deg"],
            "toolface_axis_tilt": g["toolface_axis_tilt_deg"] / se["toolface_axis_tilt_deg"],
            **{f"{a}_encoder_scale": g["encoder_scale_ppm"][a] / se["encoder_scale_ppm"][a]
               for a in AXES},
        }
        reads.append({"repeatability_mdeg": stand["repeatability_mdeg"],
                      "repeatability_se_mdeg": stand["repeatability_se_mdeg"],
                      "interval_mdeg": stand["repeatability_interval_mdeg"],
                      "revisit_repeatability_mdeg": stand["revisit_repeatability_mdeg"],
                      "geometry_z": z, "run_id": result.run_id})
    out: dict[str, Any] = {"qualifications": qualifications, "true_repeatability_mdeg":
                           true_mdeg, "axes": {}, "geometry": {}, "runs": reads}
    for a in AXES:
        value = np.array([r["repeatability_mdeg"][a] for r in reads])
        stated = np.array([r["repeatability_se_mdeg"][a] for r in reads])
        lo_hi = np.array([r["interval_mdeg"][a] for r in reads])
        revisit = np.array([r["revisit_repeatability_mdeg"][a] or np.nan for r in reads])
        out["axes"][a] = {
            "mean_mdeg": float(value.mean()), "sd_mdeg": float(value.std(ddof=1))
            if len(value) > 1 else None, "min_mdeg": float(value.min()),
            "max_mdeg": float(value.max()), "mean_stated_se_mdeg": float(stated.mean()),
            "interval_covers_truth": float(np.mean((lo_hi[:, 0] <= true_mdeg)
                                                   & (true_mdeg <= lo_hi[:, 1]))),
            "revisits_mean_mdeg": float(np.nanmean(revisit)),
            "revisits_sd_mdeg": float(np.nanstd(revisit, ddof=1)) if len(value) > 1 else None,
        }
    for name in reads[0]["geometry_z"]:
        z = np.array([r["geometry_z"][name] for r in reads])
        out["geometry"][name] = {"mean_z": float(z.mean()), "rms_z": float(np.sqrt(np.mean(
            z**2))), "max_abs_z": float(np.max(np.abs(z))), "within_1_sigma": float(np.mean(
                np.abs(z) <= 1.0)), "within_2_sigma": float(np.mean(np.abs(z) <= 2.0))}
    return out
