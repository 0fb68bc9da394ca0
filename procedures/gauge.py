"""Gauge study (`rig qualify --repeat N`): how repeatable the station's verification is.

The master probe's EOL, N times over, as the station runs it (its qualification consulted,
the seat corrected) but never written: each repetition (``repeat-k``) captures both pose
sets in one tour (``captures-k.csv``, ``validation-k.csv``), fits (``coefficients-k.json``)
and verifies against the limits. Then (``gauge``) for each verification measurement —
the INC, TF, AZ, |G|, |B| and dip errors at each validation pose — its repeatability σ
(pooled within poses over the repetitions, calib.gauge), ``%GRR = 100·6σ / (2·limit)``
with its AIAG MSA category (≤ 10 % acceptable, 10–30 % conditionally acceptable, > 30 %
unacceptable) and the number of distinct categories, each %GRR against ``[qualification]
grr_limit_percent`` (30 % by default: a conditionally acceptable station runs, an
unacceptable one is refused). The station's category is its worst measurement's; it is in
the record's summary (``msa``) and filed beside the qualifications
(rig.records.qualification ``save_gauge``), where the station's state shows it. The
largest errors of each repetition are reported too.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from calib import gauge as msa
from calib import qc
from calib.errors import CalibrationError
from calib.quantities import QUANTITIES
from procedures.capture import capture_sets, pose_sets
from procedures.fit import fit_captures, probe_counts_limit, probe_nominal, seat_correction
from procedures.identify import identify
from procedures.qualify import station_correction
from procedures.tour import CALIBRATION, VALIDATION
from procedures.verify import coefficients_digest
from rig.captures import read_captures
from rig.errors import BadInput
from rig.records import qualification as station
from rig.records import utc_now
from rig.runner import Context, Limit, Step

MAXIMA = tuple(q.max_key for q in QUANTITIES[:3])  # the largest INC, TF and AZ errors


def repetitions(ctx: Context) -> int:
    n = ctx.options.repeat
    if n is None or n < 2:
        raise BadInput("a gauge study repeats the EOL at least twice (--repeat N, N ≥ 2)")
    return n


def gauge(ctx: Context) -> None:
    n = repetitions(ctx)
    serial = ctx.config.qualification.master_serial
    if serial is None:
        raise BadInput(
            f"{ctx.config.source}: [qualification] master_serial not set: a gauge study runs "
            "on the station's master probe (or use --sim)"
        )
    station_correction(ctx)  # as an EOL would run
    sets = pose_sets(ctx, CALIBRATION, VALIDATION)
    ctx.files.record["summary"].update(coefficients_written=False, repetitions=n)
    identify(ctx, expected_serial=serial)
    runs = []
    for k in range(1, n + 1):
        with ctx.step(f"repeat-{k}") as step:
            runs.append(_repeat(ctx, step, sets, k))
    with ctx.step("gauge") as step:
        _study(ctx, step, [r for r in runs if r is not None])


def _repeat(ctx: Context, step: Step, sets: dict, k: int) -> dict | None:
    """One EOL without the write: its verification (per-pose errors), or None if it could
    not be calibrated (the step fails with the reason)."""
    files = {
        CALIBRATION: (f"captures-{k}.csv", f"samples-{k}.csv"),
        VALIDATION: (f"validation-{k}.csv", f"validation-samples-{k}.csv"),
    }
    capture_sets(ctx, step, sets, files)
    caps = read_captures(ctx.files.path(files[CALIBRATION][0]))
    val = read_captures(ctx.files.path(files[VALIDATION][0]))
    method = ctx.options.method or ctx.config.calibration.method
    try:
        coefficients = fit_captures(caps, ctx.config, method, serial=ctx.serial,
                                    nominal=probe_nominal(ctx), seat=seat_correction(ctx),
                                    saturation_counts=probe_counts_limit(ctx))
    except CalibrationError as exc:
        step.fail(f"repetition {k}: the captures cannot be calibrated: {exc}")
        return None
    ctx.files.write(f"coefficients-{k}.json", coefficients.to_json())
    limits = qc.Limits(**dataclasses.asdict(ctx.config.limits))
    result = qc.check(
        coefficients, val.poses_deg, val.acc, val.mag, limits, pose_ids=val.pose_ids,
        saturation_counts=probe_counts_limit(ctx), acc_sigma_counts=val.acc_sigma_counts(),
        mag_sigma_counts=val.mag_sigma_counts(),
        stand_repeatability_deg=ctx.config.calibration.stand_repeatability_deg,
        exceedance=False,
    )
    report = result.to_dict()
    step.record["data"].update(
        verdict=report["verdict"], poses=report["poses"], limits=report["limits"],
        coefficients_sha256=coefficients_digest(coefficients),
    )
    for q in QUANTITIES:  # as verify measures them
        step.measure(q.max_key, report[q.max_key], "" if q.unit == "fraction" else q.unit,
                     Limit(high=getattr(limits, q.limit_key)))
    for failure in result.failures:
        step.fail(f"repetition {k}: {failure}")
    return report


def _study(ctx: Context, step: Step, reports: list[dict]) -> None:
    """Each measurement's repeatability over the repetitions, and its %GRR."""
    q = ctx.config.qualification
    limits = ctx.config.limits
    if len(reports) < 2:
        step.fail(f"only {len(reports)} of the repetitions could be verified: no repeatability")
        return
    poses = [p["pose"] for p in reports[0]["poses"]]
    study: dict[str, dict] = {}
    for quantity in QUANTITIES:
        name, key, unit = quantity.key, quantity.record_key, quantity.unit
        values = np.array([
            [_value(report, pid, key) for pid in poses] for report in reports
        ], dtype=float)
        r = msa.repeatability(values)
        width = 2.0 * getattr(limits, quantity.limit_key)
        grr = msa.grr_percent(r.sigma, width)
        ndc = msa.distinct_categories(values, r.sigma)
        step.measure(f"repeatability_{key}", None if np.isnan(r.sigma) else r.sigma, unit)
        step.measure(f"grr_{name}_percent", grr, "%", Limit(high=q.grr_limit_percent))
        step.measure(f"ndc_{name}", ndc, "")
        study[key] = {"sigma": r.sigma, "dof": r.dof, "tolerance": width, "grr_percent": grr,
                      "category": msa.category(grr), "ndc": ndc, "unit": unit}
    for key in MAXIMA:
        r = msa.repeatability([[rep[key]] for rep in reports])
        step.measure(f"repeatability_{key}", r.sigma, "deg")
        study[key] = {"sigma": r.sigma, "dof": r.dof,
                      "values": [rep[key] for rep in reports]}
    judged = {k: v for k, v in study.items() if "grr_percent" in v}
    category = msa.worst_category([v["category"] for v in judged.values()])
    step.record["data"].update(repetitions=len(reports), pose_ids=poses, study=study,
                               grr_limit_percent=q.grr_limit_percent, category=category)
    summary = ctx.files.record["summary"]
    summary["gauge"] = {k: v["grr_percent"] for k, v in judged.items()}
    summary["msa"] = {
        "category": category, "grr_limit_percent": q.grr_limit_percent,
        "quantities": {k: {f: v[f] for f in ("grr_percent", "category", "ndc")}
                       for k, v in judged.items()},
    }
    path = station.save_gauge(ctx.config.records_dir, {
        "format": station.GAUGE_FORMAT, "run_id": ctx.run_id, "station": ctx.config.name,
        "studied_at": utc_now(), "master_serial": ctx.serial, "repetitions": len(reports),
        "verdict": "fail" if step.failed else "pass",
        **summary["msa"],
    })
    step.record["data"]["filed"] = str(path)
    ctx.emit("message", text=describe(summary["msa"]))


def describe(msa_summary: dict) -> str:
    """The study's finding in a line: "measurement system conditionally acceptable (AIAG
    MSA): worst %GRR INC 23.1 % (refused over 30 %)"."""
    quantities = msa_summary["quantities"]
    known = {k: v for k, v in quantities.items() if v["grr_percent"] is not None}
    if not known:
        return "measurement system not judged: no %GRR could be measured"
    worst = max(known, key=lambda k: known[k]["grr_percent"])
    label = next(q.label for q in QUANTITIES if q.record_key == worst)
    return (f"measurement system {msa_summary['category']} (AIAG MSA): worst %GRR {label} "
            f"{known[worst]['grr_percent']:.1f} % (refused over "
            f"{msa_summary['grr_limit_percent']:g} %)")


def _value(report: dict, pose_id: str, key: str) -> float:
    for p in report["poses"]:
        if p["pose"] == pose_id:
            value = p.get(key)
            return np.nan if value is None else float(value)
    return np.nan
