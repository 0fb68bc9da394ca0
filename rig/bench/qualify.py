"""The qualification benchmark (`rig qualify bench`): on the simulated bench, for each seat
tilt, an EOL of a probe in the tilted seat, the station's qualification with its master
probe, and the same EOL again — the recovered tilt against the simulator's, each EOL's
accuracy against the probe's housing, and the stand time.

The accuracy against the housing is what the probe does in the field: its coefficients
(coefficients.json) applied to what its sensors would read at 1728 housing orientations
(calib.seat.DRIFT_POSES_DEG, noise-free, from the simulated probe's true errors), the
INC, TF and AZ errors against those orientations. Before the qualification the seat's
tilt is in the coefficients; after it, only the calibration's own error is.
"""

from __future__ import annotations

import dataclasses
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

