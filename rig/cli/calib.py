"""``rig calib``: fit coefficients from captures, check them, benchmark the methods.

Exit codes: 0 success / pass, 1 fail (``check`` outside limits, or too uncertain to
judge), 2 bad input (the message on stderr, nothing written).
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import typer
from rich import box
from rich.table import Table
from rich.text import Text

from calib import bench as calib_bench
from calib import faults as faults_module
from calib import qc
from calib.errors import CalibrationError, InconsistentPoseError
from calib.fit import METHODS, Nominal
from calib.fit import fit as fit_coefficients
from calib.model import ProbeCoefficients, SensorDecomposition
from calib.quantities import ANGLES, DIP, FIELD, GRAVITY
from calib.synthetic import ACC_COUNTS_PER_G, MAG_COUNTS_PER_UT, draw_probe_truth
from calib.thermal import ThermalCoefficients, check_thermal, load_coefficients
from rig.captures import Captures, read_captures
from rig.cli import calib_faults, calib_thermal
from rig.cli.common import (
    JSON_OPTION,
    STATION_OPTION,
    calibrator_input,
    cell,
    command_group,
    console,
    counted_progress,
    fixed,
    load_station,
    print_json,
    say,
    text,
)
from rig.config import SimProbeConfig
from rig.devices import validate_serial
from rig.errors import BadInput
from rig.files import write_atomic
from rig.records.qualification import BadQualification, Qualification, SeatCorrection

app = command_group(
    "Fit calibration coefficients from captures, check them, benchmark the methods."
)

CAPTURES_ARGUMENT = typer.Argument(..., help="captures.csv (one row per pose).")
OUT_OPTION = typer.Option(
    Path("coefficients.json"), "--out", help="Where to write the coefficients."
)
COEFFICIENTS_OPTION = typer.Option(..., "--coefficients", help="coefficients.json to check.")


# ---------------------------------------------------------------- fit


STAND_OPTION = typer.Option(
    None, "--stand", help="A qualification's document (rig-qualification/1, e.g. the "
    "run's qualification.json): its seat tilt and stand geometry are corrected, and the "
    "captures are checked against that geometry.",
)


@app.command("fit")
def fit_command(
    captures_path: Path = CAPTURES_ARGUMENT,
    out: Path = OUT_OPTION,
    method: str = typer.Option(
        None, "--method", help=f"{' or '.join(METHODS)} (default: the station's, two-stage)."
    ),
    dip: float = typer.Option(
        None, "--dip", help="Local dip, degrees (default: the station's, else estimated)."
    ),
    field_ut: float = typer.Option(
        None,
        "--field-ut",
        help="Local total field, µT (default: the station's, else the field is normalised).",
    ),
    serial: str = typer.Option(None, "--serial", help="Probe serial PR-nnnnnn to record."),
    acc_counts_per_g: float = typer.Option(
        ACC_COUNTS_PER_G, "--acc-counts-per-g", help="Nominal accelerometer sensitivity."
    ),
    mag_counts_per_ut: float = typer.Option(
        MAG_COUNTS_PER_UT, "--mag-counts-per-ut", help="Nominal magnetometer sensitivity."
    ),
    no_refine: bool = typer.Option(
        False, "--no-refine", help="two-stage: stop after stage 2 (no joint refinement)."
    ),
    exclude: str = typer.Option(
        None, "--exclude", help="Pose ids to leave out, comma-separated (e.g. C05,C11)."
    ),
    stand: Path = STAND_OPTION,
    temperature_order: str = typer.Option(
        None,
        "--temperature-order",
        help="auto, 0, 1, 2 or 3: a temperature calibration (temperature_c on every row, "
        "several plateaus): the coefficients as polynomials of this order in temperature "
        "(auto: chosen by the data), written as rig-coefficients/2.",
    ),
    station: Path = STATION_OPTION,
    as_json: bool = JSON_OPTION,
) -> None:
    """Fit the coefficients of a probe from its captures and write coefficients.json.

    The captures are screened in units of their noise first: inconsistent poses (each
    named with its likely cause) or a probe that turned in its seat are refused with exit
    2 and nothing written (with --json, the refusal as one object: reason, cause, poses,
    action); `--exclude` refits without the poses named. The dip is always
    estimated; `--dip` and `--field-ut` (or the station's `[earth]`) are checks of it."""
    from procedures.fit import fit_captures  # the CLI is where rig meets procedures

    config = load_station(station)
    if temperature_order is not None:
        calib_thermal.fit_thermal(
            captures_path, out, temperature_order, dip, field_ut, serial,
            Nominal(acc_counts_per_g, mag_counts_per_ut), config, as_json,
        )
        return
    with calibrator_input():
        method = method if method is not None else config.calibration.method
        if method not in METHODS:
            raise BadInput(f"--method: expected one of {', '.join(METHODS)}, got {method!r}")
        if serial is not None:
            validate_serial(serial, "--serial")
        left_out = [p.strip() for p in exclude.split(",") if p.strip()] if exclude else []
        captures = read_captures(captures_path)
        total = field_ut if field_ut is not None else config.earth.total_field_ut
        seat = None if stand is None else _qualified_stand(stand)
        try:
            coefficients = fit_captures(
                captures, config, method, serial=serial,
                nominal=Nominal(acc_counts_per_g, mag_counts_per_ut),
                exclude=left_out, dip_deg=dip, total_field_ut=total, refine=not no_refine,
                seat=seat,
            )
        except CalibrationError as exc:
            if as_json:  # one object on stdout, also on a refusal
                print_json({"out": None, "captures": str(captures_path), "refused": True,
                            "exit_code": 2, **exc.to_dict()})
            ids = ",".join(exc.poses)
            if isinstance(exc, InconsistentPoseError) and ids and exc.recapturable:
                raise BadInput(
                    f"{exc} (to fit without them: rig calib fit {captures_path} --exclude {ids})"
                ) from exc
            raise
        decomposition = {
            "accelerometer": coefficients.accelerometer.decompose(),
            "magnetometer": coefficients.magnetometer.decompose(),
        }
        try:
            write_atomic(out, coefficients.to_json())
        except OSError as exc:
            raise BadInput(f"{out}: cannot write the coefficients ({exc.strerror})") from exc
    if as_json:
        print_json(
            {
                "out": str(out),
                "captures": str(captures_path),
                "decomposition": {k: v.to_dict() for k, v in decomposition.items()},
                "coefficients": coefficients.to_dict(),
            }
        )
        return
    nominal = {"accelerometer": acc_counts_per_g, "magnetometer": mag_counts_per_ut}
    _print_fit(captures, coefficients, decomposition, nominal, out)


def _qualified_stand(path: Path) -> SeatCorrection:
    """The seat and stand a qualification's document measured (a passing one)."""
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
        q = Qualification.from_dict(doc)
    except OSError as exc:
        raise BadInput(f"--stand {path}: cannot read it ({exc.strerror})") from exc
    except (UnicodeDecodeError, json.JSONDecodeError, BadQualification) as exc:
        raise BadInput(f"--stand {path}: not a qualification document: {exc}") from exc
    if not q.passed:
        raise BadInput(f"--stand {path}: qualification {q.run_id} failed; its corrections "
                       "are not to be used")
    return SeatCorrection.of(q)


def _print_fit(
    captures: Captures,
    c: ProbeCoefficients,
    decomposition: dict[str, SensorDecomposition],
    nominal: dict[str, float],
    out: Path,
) -> None:
    fit = c.fit
    normalised = c.reference.total_field_ut is None
    mag_unit = "unit field" if normalised else "µT"
    left_out = fit.get("excluded") or []
    title = text(
        "{} calibration of {} ({} poses{})", c.method, captures.source, fit.get("poses"),
        f", without {', '.join(left_out)}" if left_out else "",
    )
    table = Table("", "x", "y", "z", title=title, title_justify="left", box=box.SIMPLE_HEAD)
    se = fit.get("standard_errors") or {}
    for name, cal in (("accelerometer", c.accelerometer), ("magnetometer", c.magnetometer)):
        d = decomposition[name]
        unit = "g" if name == "accelerometer" else mag_unit
        rows = [("  bias (counts)", *(f"{b:+.2f}" for b in cal.bias))]
        if name in se:
            rows.append(("  bias std. error (counts)", *(f"{b:.3f}" for b in se[name]["bias"])))
        rows.append((f"  sensitivity (counts/{unit})", *(f"{k:.3f}" for k in d.sensitivity)))
        if name == "accelerometer" or not normalised:
            errors = d.scale_error(nominal[name])
            rows.append(
                (f"  scale vs nominal {nominal[name]:g} (%)", *(f"{100 * e:+.3f}" for e in errors))
            )
        a, b, g = d.nonorthogonality_deg
        rows.append(("  non-orthogonality (°)", f"α {a:+.4f}", f"β {b:+.4f}", f"γ {g:+.4f}"))
        rows.append(
            ("  misalignment (°, rotation vector)", *(f"{m:+.4f}" for m in d.misalignment_deg))
        )
        table.add_row(text("[bold]{}[/]", name))
        for row in rows:
            table.add_row(*map(cell, row))
    console.print(table)

    r = fit["residuals"]
    res = Table("at the calibration poses", "rms", "max", title_justify="left")
    for row in (
        *((f"{q.label} error (°)", fixed(r[q.rms_key]), fixed(r[q.max_key])) for q in ANGLES),
        ("| |G| − 1 | (g)", "", fixed(r[GRAVITY.max_key], ".2e")),
        ("| |B| − F | / F", "", fixed(r[FIELD.max_key], ".2e")),
        ("dip deviation (°)", "", fixed(r[DIP.max_key])),
    ):
        res.add_row(*map(cell, row))
    console.print(res)

    d = fit["dip"]
    field = "normalised" if normalised else f"{c.reference.total_field_ut:g} µT"
    reference = (
        ""
        if d.get("reference_deg") is None
        else f"; the station's {d['reference_deg']:g}°, {d['difference_deg']:+.3f}° off "
        f"(tolerance ±{d['tolerance_deg']:g}°)"
    )
    say("dip {}° ± {} (estimated{}), total field {}", f"{d['value_deg']:.4f}",
        f"{d['se_deg']:.4f}", reference, field)
    shown = (fit.get("field") or {}).get("from_nominal_sensitivity_ut")
    if shown is not None:
        say("through its nominal sensitivity the magnetometer sees a total field of {} µT",
            f"{shown:.2f}")
    st = fit.get("stand") or {}
    if st.get("estimated"):
        corr = st["correlation"]
        say(
            "stand: azimuth zero {}° ± {} against magnetic north, inclination zero {}° ± {} "
            "(their correlation {}; with the dip {} and {})",
            f"{st['azimuth_zero_deg']:+.4f}", f"{st['azimuth_zero_se_deg']:.4f}",
            f"{st['inclination_zero_deg']:+.4f}", f"{st['inclination_zero_se_deg']:.4f}",
            f"{corr['azimuth_zero_inclination_zero']:+.2f}", f"{corr['azimuth_zero_dip']:+.2f}",
            f"{corr['inclination_zero_dip']:+.2f}",
        )
    elif st:
        say("stand: azimuth zero {}°, inclination zero {}° (given, not fitted)",
            f"{st['azimuth_zero_deg']:+.4f}", f"{st['inclination_zero_deg']:+.4f}")
    cons = fit.get("consistency") or {}
    sigmas = [s for s in fit["per_pose"].get("consistency_sigma", []) if s is not None]
    worst = f"{max(sigmas):.1f} σ" if sigmas else "—"
    if cons.get("chi2_limit") is not None:
        say(
            "consistency: χ² {} for {} degrees of freedom (limit {} at a false-alarm "
            "probability of {}); every pose within its noise (the worst {})",
            f"{cons['chi2']:.1f}", cons["dof"], f"{cons['chi2_limit']:.1f}",
            f"{cons['false_alarm_probability']:g}", worst,
        )
    elif cons:
        est = cons.get("estimated_sigma_counts") or {}
        say(
            "consistency: no std columns, noise estimated from the residuals (accelerometer "
            "{} counts, magnetometer {}); every pose within it (the worst {})",
            f"{est.get('accelerometer', float('nan')):.2f}",
            f"{est.get('magnetometer', float('nan')):.2f}", worst,
        )
    if "geometry" in fit:
        g = fit["geometry"]
        say(
            "geometry: spread {}; quadric margin {}",
            ", ".join(f"{n} {g[n]['spread']:.2f}" for n in ("accelerometer", "magnetometer")),
            ", ".join(
                f"{n} {g[n]['quadric_margin']:.2f}" for n in ("accelerometer", "magnetometer")
            ),
        )
    else:
        say("geometry: the readings determine no ellipsoid; the fit started from the poses")
    if "refinement" in fit:
        ref = fit["refinement"]
        chi2 = ref["reduced_chi2"]
        say(
            "joint fit: {} evaluations, condition number {}, reduced χ² accelerometer "
            "{}, magnetometer {}{}", ref["iterations"], f"{ref['condition_number']:.3g}",
            f"{chi2['accelerometer']:.3g}", f"{chi2['magnetometer']:.3g}",
            "" if any(ref["weighted"].values()) else " (unweighted: no std columns)",
        )
    say("wrote [bold]{}[/]", out)


# ---------------------------------------------------------------- check


def _limits(
    station: Path | None, inc: float | None, az: float | None, tf: float | None,
    max_u: float | None = None,
) -> qc.Limits:
    values = dataclasses.asdict(load_station(station).limits)  # the same names as qc.Limits
    for name, value in (("inclination_deg", inc), ("azimuth_deg", az), ("toolface_deg", tf),
                        ("max_u_fraction", max_u)):
        if value is not None:
            values[name] = value
    return qc.Limits(**values)


@app.command("check")
def check_command(
    captures_path: Path = CAPTURES_ARGUMENT,
    coefficients_path: Path = COEFFICIENTS_OPTION,
    inc_limit: float = typer.Option(
        None, "--inc-limit", min=0, help="± inclination limit, ° (default: the station's, 0.1)."
    ),
    az_limit: float = typer.Option(
        None, "--az-limit", min=0, help="± azimuth limit, ° (default: the station's, 1.5)."
    ),
    tf_limit: float = typer.Option(
        None, "--tf-limit", min=0, help="± toolface limit, ° (default: the station's, 0.5)."
    ),
    max_u_fraction: float = typer.Option(
        None, "--max-u-fraction", min=0, help="Above this fraction of its limit a quantity's "
        "U leaves the verdict 'too uncertain' (default: the station's, 0.25; 0: no such rule).",
    ),
    station: Path = STATION_OPTION,
    as_json: bool = JSON_OPTION,
) -> None:
    """Apply coefficients to captures and compare INC, TF, AZ and the field with limits
    (exit 0 pass, 1 fail or too uncertain to judge)."""
    from procedures.fit import row_times  # the CLI is where rig meets procedures

    with calibrator_input():
        limits = _limits(station, inc_limit, az_limit, tf_limit, max_u_fraction)
        captures = read_captures(captures_path)
        try:
            text = coefficients_path.read_text(encoding="utf-8")
        except OSError as exc:
            raise BadInput(f"{coefficients_path}: cannot read ({exc.strerror})") from exc
        except UnicodeDecodeError as exc:
            raise BadInput(f"{coefficients_path}: not a UTF-8 text file") from exc
        try:
            coefficients = load_coefficients(text)
        except CalibrationError as exc:
            raise BadInput(f"{coefficients_path}: {exc}") from exc
        repeatability = load_station(station).calibration.stand_repeatability_deg
        if isinstance(coefficients, ThermalCoefficients):
            if captures.temperature_c is None:
                raise BadInput(
                    f"{captures_path}: no temperature_c column; {coefficients_path} is "
                    "temperature-compensated (rig-coefficients/2), so each row is judged at "
                    "its own temperature"
                )
            thermal_result = check_thermal(
                coefficients, captures.poses_deg, captures.acc, captures.mag,
                captures.temperature_c, limits, captures.pose_ids,
                acc_sigma_counts=captures.acc_sigma_counts(),
                mag_sigma_counts=captures.mag_sigma_counts(),
                stand_repeatability_deg=repeatability, time_s=row_times(captures),
            )
            result = thermal_result.result
        else:
            thermal_result = None
            result = qc.check(
                coefficients,
                captures.poses_deg,
                captures.acc,
                captures.mag,
                limits,
                pose_ids=captures.pose_ids,
                acc_sigma_counts=captures.acc_sigma_counts(),
                mag_sigma_counts=captures.mag_sigma_counts(),
                stand_repeatability_deg=repeatability,
            )
    if as_json:
        doc = result.to_dict() if thermal_result is None else thermal_result.to_dict()
        print_json({"captures": str(captures_path), "coefficients": str(coefficients_path)} | doc)
    else:
        _print_check(result, captures, coefficients_path)
        if thermal_result is not None:
            calib_thermal.print_per_temperature(thermal_result.per_temperature())
    raise typer.Exit(0 if result.passed else 1)


def _print_check(result: qc.CheckResult, captures: Captures, coefficients: Path) -> None:
    lim = result.limits
    e = result.errors
    total = result.total_field_ut
    table = Table(
        "pose",
        "AZ°",
        "INC°",
        "TF°",
        "ΔINC°",
        "ΔTF°",
        "ΔAZ°",
        "|G|−1\nmg",
        "Δ|B|\n%",
        "Δdip°",
        "",
        title=text("{} with {}", captures.source, coefficients),
        title_justify="left",
        box=box.SIMPLE_HEAD,
        collapse_padding=True,
        pad_edge=False,
    )

    def error(value: float, limit: float, spec: str = "+.3f", scale: float = 1.0) -> Text:
        if np.isnan(value):
            return text("[dim]skip[/]")
        return text("[red]{}[/]" if abs(value) > limit else "{}", format(value * scale, spec))

    for i, pid in enumerate(result.pose_ids):
        az, inc, tf = result.poses_deg[i]
        field = e.field_err[i] / (total if total is not None else 1.0)
        table.add_row(
            cell(pid),
            cell(f"{az:.1f}"),
            cell(f"{inc:.1f}"),
            cell(f"{tf:.1f}"),
            error(e.inc_err_deg[i], lim.inclination_deg),
            error(e.tf_err_deg[i], lim.toolface_deg),
            error(e.az_err_deg[i], lim.azimuth_deg),
            error(e.gravity_err_g[i], lim.gravity_g, "+.2f", 1e3),
            error(field, lim.field_fraction, "+.3f", 100.0),
            error(e.dip_err_deg[i], lim.dip_deg, "+.3f"),
            text("[green]ok[/]" if result.pose_pass[i] else "[red]FAIL[/]"),
        )
    console.print(table)
    say(
        "max |error|: INC {}° (±{}), TF {}° (±{}), AZ {}° (±{}); TF and AZ checked up to "
        "|INC| {}° and {}°",
        *(part for q in ANGLES
          for part in (fixed(result.max_abs(q.record_key)), f"{getattr(lim, q.limit_key):g}")),
        f"{lim.toolface_max_inclination_deg:g}", f"{lim.azimuth_max_inclination_deg:g}",
    )
    say(
        "expanded uncertainty (k = 2) at the worst pose: INC ±{}°, TF ±{}°, AZ ±{}° (from {}); "
        "{} decision{}",
        fixed(result.max_uncertainty("inc")), fixed(result.max_uncertainty("tf")),
        fixed(result.max_uncertainty("az")), ", ".join(result.uncertainty_sources) or "nothing",
        lim.decision, " (pass only if |error| + U ≤ limit)" if lim.decision == "guarded" else "",
    )
    off = result.stand_offsets_deg
    say("read-back corrected by the fit's stand offsets: azimuth zero {}°, inclination zero {}°",
        f"{off[0]:+.4f}", f"{off[1]:+.4f}")
    if result.exceedance:
        say(
            "chance that the probe exceeds a limit anywhere in orientation space: {}",
            ", ".join(
                f"{q.upper()} {x['probability']:.2g}"
                + (" (at most)" if x["method"].startswith("union") else "")
                for q, x in result.exceedance.items()
            ),
        )
    for line in result.failures:
        say("[red]{}[/]", line)
    for line in result.too_uncertain_reasons():
        say("[yellow]{}[/]", line)
    colour = {"pass": "green", "fail": "red"}.get(result.verdict, "yellow")
    say(f"verdict: [bold {colour}]{{}}[/]", result.verdict.upper())


# ---------------------------------------------------------------- bench


@app.command("bench")
def bench_command(
    probes: int = typer.Option(
        None, "--probes", min=1, help="Simulated probes (default 100; --faults: 1000)."
    ),
    seed: int = typer.Option(0, "--seed", help="Random seed (the run is reproducible)."),
    poses: str = typer.Option(
        "default",
        "--poses",
        help="Calibration pose set: a name or a .toml path (of a file with roles, its "
        "calibration poses).",
    ),
    timing_captures: int = typer.Option(
        10_000, "--timing-captures", min=9, help="Captures in the timed fit."
    ),
    faults: bool = typer.Option(
        False,
        "--faults",
        help="The fault campaign instead: misreads, slips in the seat, magnetic "
        "disturbances, a magnetised tool, a magnetic fixture, a magnetisation jump, the "
        "stand's geometry, vibration (in and slower than a window), stuck, clipped, noisy "
        "and nonlinear axes, a warming probe, wrong reference field, stand offsets; each "
        "accepted fit verified with its U; --probes good probes per good case (default 1000).",
    ),
    fault_probes: int = typer.Option(
        200, "--fault-probes", min=1, help="--faults: probes per faulty case."
    ),
    thermal: bool = typer.Option(
        False,
        "--thermal",
        help="The temperature calibration instead: probes with realistic temperature "
        "drifts captured at the [thermal] plateaus; the worst INC/AZ/TF error anywhere in "
        "the range with the order chosen by the data, with order 0 and with a room-"
        "temperature calibration, and the residual bias and scale against the ISCWSA MWD "
        "1σ terms (default 200 probes).",
    ),
    thermal_method: str = typer.Option(
        "plateaus", "--method", help="--thermal: how the probes are taken through "
        "temperature: plateaus (soaked at each) or sweep (ramped while the poses are "
        "toured again and again).",
    ),
    lag_s: float = typer.Option(
        30.0, "--thermometer-lag-s", min=0.0, help="--thermal: the probes' thermometer "
        "lags their sensors by this (s, first order).",
    ),
    station: Path = STATION_OPTION,  # --thermal: each probe verified as its station would
    kinds: str = typer.Option(
        None, "--kinds", help="--faults: only the cases of these kinds, comma-separated "
        f"({', '.join(faults_module.KINDS)}; a qualified stand's cases count as clean).",
    ),
    validation_poses: str = typer.Option(
        None, "--validation-poses", help="--faults: where each accepted fit is verified "
        "(default: the pose set's validation poses, or validation-16).",
    ),
    samples: int = typer.Option(
        None,
        "--samples",
        min=1,
        max=100_000,
        help="Noise per pose of this many samples of the simulated probe ([sim.probe] "
        "acc_noise_mg, mag_noise_ut per sample); default 0.2 mg and 0.02 % of the field.",
    ),
    stand_mdeg: float = typer.Option(
        None,
        "--stand-repeatability-mdeg",
        min=0.0,
        help="The stand's repeatability, 1σ per axis and move (default 0; --faults: 3).",
    ),
    as_json: bool = JSON_OPTION,
) -> None:
    """Monte Carlo benchmark of both methods against the Cramér–Rao bound, or (--faults)
    of how the calibrator handles the faults a line meets."""
    from procedures.posesets import load_pose_set  # the CLI is where rig meets procedures

    noise = _bench_noise(samples, stand_mdeg, 3.0 if faults else 0.0)
    if thermal:
        calib_thermal.thermal_bench(poses, seed, probes or 200, as_json, load_station(station),
                                    thermal_method, lag_s)
        return
    if faults:
        calib_faults.run(poses, validation_poses, seed, probes, fault_probes, noise, as_json,
                         kinds)
        return
    with calibrator_input():
        pose_set = load_pose_set(poses, "calibration")
        probes = probes if probes is not None else 100
        settings = calib_bench.BenchSettings(probes=probes, seed=seed, **noise)
        with counted_progress("simulated probe", probes, as_json) as advance:
            result = calib_bench.run(pose_set.as_array(), settings, progress=advance)
        timings = _time_fits(timing_captures, settings)
    doc = result.to_dict() | {
        "pose_set": pose_set.source,
        "timing": {"captures": timing_captures, "fit_s": timings},
    }
    if as_json:
        print_json(doc)
        return
    _print_bench(result, pose_set.source, timing_captures, timings)


def _bench_noise(
    samples: int | None, stand_mdeg: float | None, default_stand_mdeg: float
) -> dict[str, float]:
    """BenchSettings' noise: per pose, from ``samples`` of the simulated probe if given."""
    noise = {
        "stand_repeatability_deg": (default_stand_mdeg if stand_mdeg is None else stand_mdeg)
        * 1e-3
    }
    if samples is not None:
        probe, field_ut = SimProbeConfig(), calib_bench.BenchSettings().total_field_ut
        noise["acc_noise_g"] = probe.acc_noise_mg * 1e-3 / np.sqrt(samples)
        noise["mag_noise_fraction"] = probe.mag_noise_ut / field_ut / np.sqrt(samples)
    return noise


def _time_fits(n: int, settings: calib_bench.BenchSettings) -> dict[str, float]:
    rng = np.random.default_rng(settings.seed + 1)
    truth = draw_probe_truth(rng)
    poses = calib_bench.random_poses(rng, n)
    acc, mag = calib_bench.simulate(
        truth,
        poses,
        settings.dip_deg,
        settings.total_field_ut,
        settings.acc_sigma_counts,
        settings.mag_sigma_counts,
        rng,
    )
    out = {}
    for method in METHODS:
        start = time.perf_counter()
        fit_coefficients(
            poses,
            acc,
            mag,
            method=method,  # type: ignore[arg-type]
            total_field_ut=settings.total_field_ut,
        )
        out[method] = time.perf_counter() - start
    return out


def _print_bench(
    result: calib_bench.BenchResult, source: str, n_timing: int, timings: dict[str, float]
) -> None:
    s = result.settings
    say(
        "{} simulated probes (seed {}), calibrated on {} poses ({}), scored on {} validation "
        "poses; noise per pose {} mg and {} % of the {} µT field, stand repeatability {} mdeg, "
        "dip {}° (estimated by the fits); TF and AZ scored up to |INC| {}°",
        s.probes, s.seed, result.poses, source, result.validation_poses,
        f"{s.acc_noise_g * 1e3:.3g}", f"{100 * s.mag_noise_fraction:.3g}",
        f"{s.total_field_ut:g}", f"{s.stand_repeatability_deg * 1e3:g}",
        f"{s.dip_deg:g}", f"{s.azimuth_max_inclination_deg:g}",
    )
    table = Table(
        "method",
        "",
        "median",
        "p95",
        "max",
        "rms",
        "CRB rms",
        "rms/CRB",
        "noise-free max",
        title="|error| on the validation poses (°)",
        title_justify="left",
        box=box.SIMPLE_HEAD,
        collapse_padding=True,
        pad_edge=False,
    )
    for m in result.methods:
        crb = {"inc": (m.crb_inc_rms_deg, m.inc_ratio), "az": (m.crb_az_rms_deg, m.az_ratio)}
        for key, stats in (("inc", m.inc), ("tf", m.tf), ("az", m.az)):
            bound, ratio = crb.get(key, (None, None))
            table.add_row(*map(cell, (
                m.method if key == "inc" else "",
                key.upper(),
                fixed(stats.median),
                fixed(stats.p95),
                fixed(stats.max),
                fixed(stats.rms),
                fixed(bound),
                fixed(ratio, ".2f"),
                fixed(m.noise_free_max_deg[key], ".1e"),
            )))
        table.add_section()
    console.print(table)
    for m in result.methods:
        if m.refused:
            say("[yellow]{}: {} fit(s) refused[/]", m.method, m.refused)
        for line in m.refusals:
            say("[yellow]{} refused[/] {}", m.method, line)
    say("fit of {} captures: {}", n_timing, ", ".join(f"{k} {v:.3f} s" for k, v in timings.items()))
