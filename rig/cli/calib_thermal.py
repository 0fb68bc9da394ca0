"""``rig calib`` for temperature calibration: ``fit --temperature-order`` (the captures of
plateaus or of a sweep, written as ``rig-coefficients/2``), the per-temperature table of
``check``, and ``bench --thermal``.
"""

from __future__ import annotations

from pathlib import Path

from rich import box
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table
from rich.text import Text

from calib.fit import Nominal
from calib.thermal import ThermalCoefficients
from rig.captures import read_captures
from rig.cli.common import (
    calibrator_input,
    cell,
    console,
    err_console,
    fixed,
    print_json,
    say,
    text,
)
from rig.config import StationConfig
from rig.devices import validate_serial
from rig.errors import BadInput
from rig.files import write_atomic


def fit_thermal(
    captures_path: Path, out: Path, order_text: str, dip: float | None,
    field_ut: float | None, serial: str | None, nominal: Nominal, config: StationConfig,
    as_json: bool,
) -> None:
    from procedures.fit import fit_thermal_captures

    with calibrator_input():
        order = temperature_order(order_text, "--temperature-order")
        if serial is not None:
            validate_serial(serial, "--serial")
        captures = read_captures(captures_path)
        total = field_ut if field_ut is not None else config.earth.total_field_ut
        coefficients = fit_thermal_captures(
            captures, config, order, serial=serial, nominal=nominal, dip_deg=dip,
            total_field_ut=total,
        )
        try:
            write_atomic(out, coefficients.to_json())
        except OSError as exc:
            raise BadInput(f"{out}: cannot write the coefficients ({exc.strerror})") from exc
    if as_json:
        print_json({"out": str(out), "captures": str(captures_path),
                    "coefficients": coefficients.to_dict()})
        return
    print_thermal_fit(coefficients, text("{}", captures.source))
    say("written: {}", str(out))


def temperature_order(value: str, where: str) -> int | str:
    if value == "auto":
        return value
    if value in ("0", "1", "2", "3"):
        return int(value)
    raise BadInput(f"{where}: expected auto, 0, 1, 2 or 3, got {value!r}")


def print_thermal_fit(c: ThermalCoefficients, source: Text) -> None:
    """The order chosen, and the residuals against temperature (rig calib fit, rig thermal)."""
    fit = c.fit
    sel = fit.get("order_selection") or {}
    say(
        "temperature calibration of {}: order {} ({}), T0 {} °C, range {} … {} °C, "
        "{} plateaus, {} poses",
        source, c.order, sel.get("mode", "?"), f"{c.reference_c:g}", f"{c.min_c:.1f}",
        f"{c.max_c:.1f}", fit.get("plateaus"), fit.get("poses"),
    )
    if sel.get("candidates"):
        say(
            "order test (F-test against the highest, keep the lowest with p > {}): {}",
            f"{sel['significance']:g}",
            ", ".join(f"K={s['order']} p={s['p_against_highest']:.3g}" for s in sel["candidates"]),
        )
    table = Table("plateau °C", "poses", "INC rms°", "INC max°", "AZ rms°", "AZ max°",
                  "TF max°", "whitened rms acc/mag", title="residuals against temperature",
                  title_justify="left", box=box.SIMPLE_HEAD)
    for row in fit.get("residuals_vs_temperature") or []:
        w = row["whitened_rms"]
        table.add_row(
            cell(f"{row['temperature_c']:.1f}"), cell(str(row["poses"])),
            cell(fixed(row["rms_inc_err_deg"])), cell(fixed(row["max_inc_err_deg"])),
            cell(fixed(row["rms_az_err_deg"])), cell(fixed(row["max_az_err_deg"])),
            cell(fixed(row["max_tf_err_deg"])),
            cell(f"{w['accelerometer']:.2f} / {w['magnetometer']:.2f}"),
        )
    console.print(table)
    stand = fit.get("stand") or {}
    say("dip {}°, stand azimuth zero {}°, inclination zero {}°",
        fixed((fit.get("dip") or {}).get("value_deg"), ".3f"),
        fixed(stand.get("azimuth_zero_deg"), "+.4f"),
        fixed(stand.get("inclination_zero_deg"), "+.4f"))


def print_per_temperature(rows: list[dict]) -> None:
    table = Table("°C", "poses", "INC max°", "AZ max°", "TF max°", "", title="per temperature",
                  title_justify="left", box=box.SIMPLE_HEAD)
    for r in rows:
        table.add_row(
            cell(f"{r['temperature_c']:.1f}"), cell(str(r["poses"])),
            cell(fixed(r["max_inc_err_deg"])), cell(fixed(r["max_az_err_deg"])),
            cell(fixed(r["max_tf_err_deg"])),
            text("[green]ok[/]" if r["pass"] else "[red]FAIL[/]"),
        )
    console.print(table)


def thermal_bench(poses: str, seed: int, probes: int, as_json: bool, config: StationConfig,
                  method: str = "plateaus", lag_s: float = 30.0) -> None:
    """The bench; each probe verified as ``config``'s station would: its [limits], its
    validation poses at its [thermal] validation temperatures."""
    import dataclasses

    from calib import qc
    from calib import thermal_bench as bench
    from procedures.posesets import load_pose_set

    with calibrator_input():
        pose_set = load_pose_set(poses, "calibration")
        validation = load_pose_set(config.calibration.validation_poses, "validation")
        if method not in bench.CAPTURE_METHODS:
            raise BadInput(f"--method: expected {' or '.join(bench.CAPTURE_METHODS)}, got "
                           f"{method!r}")
        settings = bench.ThermalBenchSettings(
            probes=probes, seed=seed, capture=method, thermometer_lag_s=lag_s,
            limits=qc.Limits(**dataclasses.asdict(config.limits)),
            validation_c=config.thermal.validation_points_c,
        )
        with Progress(
            TextColumn("simulated probe {task.completed}/{task.total}"), BarColumn(),
            TimeRemainingColumn(), console=err_console, transient=True, disable=as_json,
        ) as progress:
            task = progress.add_task("bench", total=probes)
            result = bench.run_thermal(
                pose_set.as_array(), validation.as_array(), settings,
                progress=lambda k, n: progress.update(task, completed=k),
            )
    doc = result.to_dict() | {"pose_set": pose_set.source,
                              "validation_pose_set": validation.source}
    if as_json:
        print_json(doc)
        return
    say("temperature calibration bench: {} probes, {} poses at each of {} °C; scored on {} "
        "poses at {} … {} °C every {} °C", probes, result.poses,
        ", ".join(f"{t:g}" for t in settings.plateaus_c), result.score_poses,
        f"{result.score_temperatures_c[0]:g}", f"{result.score_temperatures_c[-1]:g}",
        f"{settings.score_step_c:g}")
    if result.chamber_s is not None:
        lag = result.lag_estimated_s
        say("sweep: {} rows over {} s of chamber time ({} h); thermometer lag {} s, estimated "
            "{}", result.sweep_rows, f"{result.chamber_s:.0f}", f"{result.chamber_s / 3600:.2f}",
            f"{settings.thermometer_lag_s:g}",
            "—" if lag is None else f"{lag[0]:.1f} … {lag[1]:.1f} s")
    table = Table("method", "max INC°", "max AZ°", "max TF°", "p95 INC°", "p95 AZ°",
                  "acc bias m/s²", "acc scale", "mag bias nT", "mag scale", "within ISCWSA",
                  "fit refused", "accepted", "refused", "accepted outside", box=box.SIMPLE_HEAD)
    for m in result.methods:
        table.add_row(*map(cell, (
            m.method, f"{m.max_inc_err_deg:.4f}", f"{m.max_az_err_deg:.3f}",
            f"{m.max_tf_err_deg:.3f}", f"{m.p95_inc_err_deg:.4f}", f"{m.p95_az_err_deg:.3f}",
            f"{m.max_acc_bias_m_per_s2:.4f}", f"{m.max_acc_scale:.5f}",
            f"{m.max_mag_bias_nt:.1f}", f"{m.max_mag_scale:.5f}",
            f"{100 * m.within_iscwsa_fraction['all']:.0f} %", str(m.refused), str(m.accepted),
            str(m.refused_by_verification), str(m.accepted_outside_limits),
        )))
    console.print(table)
    lim = settings.limits
    say("verified as the station does: {} ({} poses) at {} °C against INC ±{}°, AZ ±{}°, "
        "TF ±{}° ({} decision); the truth over the whole grid and range", validation.source,
        len(validation.as_array()), ", ".join(f"{t:g}" for t in settings.validation_c),
        f"{lim.inclination_deg:g}", f"{lim.azimuth_deg:g}", f"{lim.toolface_deg:g}",
        lim.decision)
    for m in result.methods:
        refused = [k for k, o in enumerate(result.outcomes) if not o[m.method]["accepted"]]
        outside = [k for k, o in enumerate(result.outcomes)
                   if o[m.method]["accepted"] and o[m.method]["within_limits"] is False]
        say("{}: refused {}; accepted outside the limits: {} (target 0){}", m.method,
            _probes(refused), _probes(outside),
            f"; refused although within: {m.refused_within_limits}"
            if m.refused_within_limits else "")
    say("ISCWSA MWD 1σ: accelerometer bias {} m/s², scale {}; magnetometer bias {} nT, "
        "scale {} (worst axis and temperature of each probe); orders chosen: {}",
        f"{bench.ISCWSA_ACC_BIAS_M_PER_S2:g}", f"{bench.ISCWSA_ACC_SCALE:g}",
        f"{bench.ISCWSA_MAG_BIAS_NT:g}", f"{bench.ISCWSA_MAG_SCALE:g}",
        ", ".join(f"{k}: {v}" for k, v in sorted(result.orders.items())))


def _probes(ks: list[int]) -> str:
    if not ks:
        return "none"
    shown = ", ".join(str(k) for k in ks[:12])
    return f"{len(ks)} (probe {shown}{', …' if len(ks) > 12 else ''})"
