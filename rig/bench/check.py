"""The check benchmark (`rig check bench`): on the simulated bench, qualify clean stands,
then check each after a change the simulator has and the station was not told of — a seat
field pointing a random way, or the stand's inclination axis tilting — through the real
stacks, as `rig check --sim` does. For each change: how often a check fails and names its
cause (the detection rate; with no change, the false-alarm rate) with its 95 %
Clopper–Pearson interval, the seat's field the check measured against the simulator's in
units of the standard error it stated, the smallest change a check of this noise sees with
99 % (from its own covariance, calib.check.detectable), and its stand time.
"""

from __future__ import annotations

import dataclasses
import json
import math
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from scipy.special import betaincinv

from calib.check import QUANTITY_NAMES
from procedures import execute
from rig.config import ChecksConfig, SimConfig, SimStandConfig, SimStandGeometry, StationConfig
from rig.errors import RigError
from rig.prompts import Prompts
from rig.runner import RunOptions, RunResult
from rig.sim.operator import SimOperator


def clopper_pearson(k: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """The exact (Clopper–Pearson) interval of a rate of ``k`` in ``n``."""
    a = (1.0 - level) / 2.0
    low = 0.0 if k == 0 else float(betaincinv(k, n - k + 1, a))  # the beta quantiles
    high = 1.0 if k == n else float(betaincinv(k + 1, n - k, 1.0 - a))
    return low, high


RETRIES = 2  # a run that ends in a device error (a loaded host's timeout) is run again


def _run(procedure: str, config: StationConfig, errors: list[str]) -> RunResult:
    """A run that reached a verdict; one that did not is noted in ``errors`` and run again
    (up to ``RETRIES`` times): the station's troubles are not the check's findings."""
    for _ in range(RETRIES + 1):
        prompts = Prompts()
        SimOperator(prompts)  # answers at once; the bench turns the probe when asked to
        result = execute(RunOptions(procedure), config, sim=True, prompts=prompts)
        if result.status in ("pass", "fail"):
            return result
        errors.append(f"{procedure} {result.run_id}: {result.status}: "
                      f"{result.record['summary'].get('reason')}")
    raise RigError(f"{procedure} on the simulated bench did not reach a verdict "
                   f"{RETRIES + 1} times: {errors[-1]}")


def _stand(config: StationConfig, **changes: Any) -> StationConfig:
    return dataclasses.replace(config, sim=dataclasses.replace(
        config.sim, stand=dataclasses.replace(config.sim.stand, **changes)))


def _direction(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def run_bench(
    fields_ut: list[float], axis_tilts_deg: list[float], trials: int, qualifications: int,
    seed: int = 0, progress: Callable[[str], None] | None = None,
) -> list[dict[str, Any]]:
    """One row per change: the seat fields (µT), then the stand's inclination axis tilts
    (degrees), each checked ``trials`` times after each of ``qualifications``; ``progress``
    hears a line per check."""
    rng = np.random.default_rng(seed)
    started = time.monotonic()
    changes = [("seat", f) for f in fields_ut] + [("stand", t) for t in axis_tilts_deg]
    found: dict[int, list[dict[str, Any]]] = {k: [] for k in range(len(changes))}
    qualify_s: list[float] = []
    errors: list[str] = []
    for q in range(qualifications):
        with tempfile.TemporaryDirectory() as tmp:
            config = StationConfig(
                name="check-bench", records_dir=Path(tmp) / "runs",
                checks=ChecksConfig(enabled=True, every_runs=0, every_hours=0.0,
                                    at_start=False),
                sim=SimConfig(time_scale=0.0, stand=SimStandConfig()),
            )
            qualified = _run("qualify", config, errors)
            if qualified.status != "pass":
                raise RigError("the clean stand did not qualify: "
                               f"{qualified.record['summary'].get('reason')}")
            qualify_s.append(qualified.record["summary"]["cycle_time_s"])
            for k, (what, size) in enumerate(changes):
                for _ in range(trials):
                    truth = np.zeros(3)
                    if what == "seat":
                        truth = size * _direction(rng)
                        changed = _stand(config, seat_field_ut=tuple(truth.tolist()))
                    else:
                        changed = _stand(config, geometry=SimStandGeometry(
                            inclination_axis_tilt_deg=(size, 0.0)))
                    found[k].append(_trial(_run("check", changed, errors), truth))
                    if progress is not None:
                        last = found[k][-1]
                        progress(f"qualification {q + 1}/{qualifications} {what} {size:g}: "
                                 f"{'FAIL ' + str(last['cause']) if last['failed'] else 'pass'}"
                                 f" ({len(found[k])} of this change)")
    return [_row(what, size, found[k], qualify_s, time.monotonic() - started) | {
        "runs_without_verdict": errors} for k, (what, size) in enumerate(changes)]


def _trial(result: RunResult, truth_ut: np.ndarray) -> dict[str, Any]:
    doc = json.loads((result.run_dir / "check.json").read_text(encoding="utf-8"))
    groups = {g["key"]: g for g in doc.get("groups", [])}
    # the seat's field, x y z: the first three of the check's terms (calib.quantities)
    now = np.array([doc["now"][k] for k in QUANTITY_NAMES[:3]]) if "now" in doc else None
    se = None
    if "estimate" in doc:
        cov = np.array(doc["estimate"]["covariance"], float)[:3, :3]
        se = np.sqrt(np.diag(cov))
    return {
        "failed": result.status == "fail",
        "cause": doc.get("cause"),
        "field_z": None if now is None or se is None else ((now - truth_ut * 1e3) / se).tolist(),
        "detectable": {k: g["detectable"] for k, g in groups.items()},
        "stand_time_s": result.record["summary"]["cycle_time_s"],
    }


def _row(what: str, size: float, trials: list[dict[str, Any]], qualify_s: list[float],
         wall_s: float) -> dict[str, Any]:
    n = len(trials)
    failed = sum(t["failed"] for t in trials)
    named = sum(t["failed"] and t["cause"] == what for t in trials)
    low, high = clopper_pearson(failed, n)
    z = [v for t in trials if what == "seat" and t["field_z"] for v in t["field_z"]]
    key = "seat_field" if what == "seat" else "stand_axis_tilt"
    seen = [t["detectable"][key] for t in trials if key in t["detectable"]]
    unit = " µT" if what == "seat" else "°"
    times = [t["stand_time_s"] for t in trials]
    return {
        "change": f"{'seat field' if what == 'seat' else 'inclination axis tilt'} "
                  f"{size:g}{unit}",
        "what": what, "size": size, "checks": n, "failed": failed, "named": named,
        "rate": failed / n, "rate_low": low, "rate_high": high,
        "field_z_rms": math.sqrt(statistics.fmean(v * v for v in z)) if z else None,
        "detectable": (f"{statistics.median(seen):.3g}{' nT' if what == 'seat' else '°'}"
                       if seen else "—"),
        "stand_time_s": {"median": statistics.median(times), "max": max(times)},
        "qualify_stand_time_s": statistics.fmean(qualify_s),
        "wall_s": wall_s,
    }
