"""``rig calib bench --faults``: the fault campaign (calib.fault_campaign) — its run and its
table, the right-cause rate over the faulty cases, the refusals without a cause or a pose,
the exceptions, and for good probes their acceptance, the verdicts on validation captures
and how often the stated U covers their true errors.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from rich import box
from rich.table import Table

from calib import bench as calib_bench
from calib import fault_campaign, qc
from calib import faults as calib_faults
from calib.quantities import AZ, INC
from rig.cli.common import (
    calibrator_input,
    console,
    counted_progress,
    fixed,
    print_json,
    say,
)
from rig.errors import BadInput


def selected_cases(kinds: str | None) -> tuple[calib_faults.Fault, ...]:
    """The campaign's cases, or those of the kinds named (comma-separated)."""
    cases = fault_campaign.default_faults()
    if kinds is None:
        return cases
    wanted = {k.strip() for k in kinds.split(",") if k.strip()}
    unknown = sorted(wanted - set(calib_faults.KINDS))
    if unknown:
        raise BadInput(f"--kinds: no fault kind {', '.join(map(repr, unknown))} "
                       f"(expected {', '.join(calib_faults.KINDS)})")
    return tuple(c for c in cases if c.kind in wanted)


def run(
    poses: str,
    validation_poses: str | None,
    seed: int,
    probes: int | None,
    fault_probes: int,
    noise: dict[str, float],
    as_json: bool,
    kinds: str | None = None,
) -> None:
    from procedures.posesets import load_pose_set  # the CLI is where rig meets procedures

    with calibrator_input():
        pose_set = load_pose_set(poses, "calibration")
        validation = _validation(poses, validation_poses)
        settings = calib_bench.BenchSettings(seed=seed, **noise)
        cases = selected_cases(kinds)
        with counted_progress("simulated probe", 1, as_json) as advance:
            results = fault_campaign.run_campaign(
                pose_set.as_array(), cases, settings,
                clean_probes=probes if probes is not None else 1000,
                fault_probes=fault_probes, progress=advance, validation_deg=validation.as_array(),
            )
    rows = [r.to_dict() for r in results]
    doc = {
        "pose_set": pose_set.source,
        "poses": len(pose_set),
        "validation_pose_set": validation.source,
        "validation_poses": len(validation),
        "settings": dataclasses.asdict(settings),
        "limits": dataclasses.asdict(qc.Limits()),
        "bad_inc_deg": fault_campaign.BAD_INC_DEG,
        "bad_az_deg": fault_campaign.BAD_AZ_DEG,
        "cases": rows,
        "summary": fault_campaign.summary(rows),
    }
    if as_json:
        print_json(doc)
        return
    print_campaign(doc)


def _validation(poses: str, validation_poses: str | None) -> Any:
    """The validation poses: named, else the calibration set's own (a file with roles),
    else validation-16."""
    from procedures.posesets import load_pose_set

    if validation_poses is not None:
        return load_pose_set(validation_poses, "validation")
    whole = load_pose_set(poses)
    return whole.role("validation") if whole.roles is not None else load_pose_set(
        "validation-16", "validation")


def _pct(x: float | None) -> str:
    return "—" if x is None else f"{100 * x:.1f}%"


def print_campaign(doc: dict) -> None:
    """The fault campaign's table, from its ``--json`` document."""
    s, rows = doc["settings"], doc["cases"]
    say(
        "fault campaign on {} poses ({}), seed {}: noise per pose {} mg and {} % of the {} µT "
        "field, stand repeatability {}° per axis; bad = max INC > {}° or AZ > {}° on {} unseen "
        "poses; named poses recaptured up to 2 times; +offsets: the stand's azimuth zero 0.5° "
        "off magnetic north, its inclination zero 0.1°; verified on the {} validation poses "
        "of {} ({} samples each)",
        doc["poses"], doc["pose_set"], s["seed"], f"{s['acc_noise_g'] * 1e3:.3g}",
        f"{100 * s['mag_noise_fraction']:.3g}", f"{s['total_field_ut']:g}",
        f"{s['stand_repeatability_deg']:g}", f"{doc['bad_inc_deg']:g}", f"{doc['bad_az_deg']:g}",
        len(calib_bench.validation_grid()), doc["validation_poses"],
        doc["validation_pose_set"], s["validation_samples_per_pose"],
    )
    table = Table(
        "case", "n", "refused\n1st fit", "named", "right\ncause", "refused\nfinally", "bad",
        "max\nINC°", "max\nAZ°", "grid\n≤ 2σ", "U\ncovers", "passed", "too\nuncertain",
        title="the calibrator against the faults a line meets (good probes' rows: false "
        "refusals)", title_justify="left", box=box.SIMPLE_HEAD, collapse_padding=True,
        pad_edge=False,
    )
    table.columns[0].no_wrap = True
    for r in rows:
        first = r["detection_rate"]
        grid = r["grid_within_2sigma"]
        covers = r["u_covers_true_error"]
        table.add_row(
            r["fault"], str(r["probes"]),
            _pct(first if first is not None else r["false_refusal_rate_first_fit"]),
            _pct(r["named_rate"]), _pct(r["cause_right_rate"]),
            _pct(r["refusal_rate_after_recapture"]), str(r["silently_bad"]),
            fixed(r[INC.max_key], ".3f"), fixed(r[AZ.max_key], ".3f"),
            _pct(None if grid["inc"] is None else min(grid["inc"], grid["az"] or 1.0)),
            _pct(None if covers["inc"] is None else min(v for v in covers.values()
                                                       if v is not None)),
            str(r["verdicts"].get("pass", 0)), str(r["verdicts"].get("too uncertain", 0)),
        )
    console.print(table)
    m = doc["summary"]
    say("the refusals of faulty captures named the right cause {} of {} times ({}); "
        "{} exceptions, {} refusals named no cause, {} no pose; good probes accepted {} of {}; "
        "the largest U / limit of a verdict that passed {}",
        m["right_cause"], m["refusals_of_faulty_captures"], _pct(m["right_cause_rate"]),
        m["exceptions"], m["refusals_naming_no_cause"], m["refusals_naming_no_pose"],
        m["good_accepted"], m["good_probes"],
        fixed(m["largest_u_over_limit_of_a_pass"], ".3f"))
