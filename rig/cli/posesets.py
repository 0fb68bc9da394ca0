"""``rig posesets``: design pose sets for information and stand time, and show what a set
gives (Cramér–Rao bound, blind directions, coverage, tour time, where its poses lie).

The stand's kinematics default to the RS-3's datasheet values and the station's stand
map (travel); the noise to the simulated bench's (``[sim.probe]``, ``[sim.stand]``) and
the site to ``[earth]`` or the simulated world's field. Exit codes: 0 success, 2 bad
input (a pose-set file, an option, a budget no design meets).
"""

from __future__ import annotations

import json
import textwrap
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import typer
from rich import box
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from calib import design, information, qc, tour
from calib.quantities import QUANTITIES
from rig.cli.common import (
    JSON_OPTION,
    STATION_OPTION,
    cell,
    command_group,
    console,
    err_console,
    exits_on_error,
    load_station,
    print_json,
    say,
)
from rig.config import StationConfig
from rig.errors import BadInput
from rig.files import write_atomic
from rig.sim.world import EarthField
from rig.stand.map import RS3_SETTINGS, AxisSettings, kinematics, parse_map

app = command_group("Design pose sets for information and stand time; show what a set gives.")

OUT_OPTION = typer.Option(..., "--out", help="Where to write the pose-set file (.toml).")
SPEED_OPTION = typer.Option(
    RS3_SETTINGS.speed_deg_s, "--speed-deg-s", min=0.001, help="Every axis' SPEED, °/s."
)
ACCEL_OPTION = typer.Option(
    RS3_SETTINGS.accel_deg_s2, "--accel-deg-s2", min=0.001, help="Every axis' ACCEL, °/s²."
)
WINDOW_OPTION = typer.Option(
    RS3_SETTINGS.inpos_window_deg, "--inpos-window-deg", min=0.0, help="INPOS_WINDOW, °."
)
INPOS_OPTION = typer.Option(
    RS3_SETTINGS.inpos_time_s, "--inpos-time-s", min=0.0, help="INPOS_TIME, s."
)
ACC_NOISE_OPTION = typer.Option(
    None, "--acc-noise-mg", min=0.0, help="Per-sample noise, mg (default: [sim.probe])."
)
MAG_NOISE_OPTION = typer.Option(
    None, "--mag-noise-ut", min=0.0, help="Per-sample noise, µT (default: [sim.probe])."
)
STAND_NOISE_OPTION = typer.Option(
    None,
    "--stand-repeatability-mdeg",
    min=0.0,
    help="The stand's repeatability per move and axis, mdeg (default: [sim.stand]).",
)


@dataclass(frozen=True)
class _Station:
    kin: tour.StandKinematics
    noise: information.Noise
    limits: qc.Limits
    sample_rate_hz: float
    samples_per_pose: int
    validation_samples_per_pose: int


def _station(
    config: StationConfig,
    speed: float,
    accel: float,
    window: float,
    inpos: float,
    acc_noise_mg: float | None,
    mag_noise_ut: float | None,
    stand_mdeg: float | None,
) -> _Station:
    stand_map = parse_map(config.stand.map, config.source)
    kin = kinematics(stand_map, AxisSettings(speed, accel, window, inpos))
    world = EarthField()  # the simulated site
    sim = config.sim
    noise = information.Noise(
        acc_g=(sim.probe.acc_noise_mg if acc_noise_mg is None else acc_noise_mg) * 1e-3,
        mag_ut=sim.probe.mag_noise_ut if mag_noise_ut is None else mag_noise_ut,
        stand_deg=(sim.stand.repeatability_mdeg if stand_mdeg is None else stand_mdeg) * 1e-3,
        dip_deg=config.earth.dip_deg if config.earth.dip_deg is not None else world.dip_deg,
        total_field_ut=config.earth.total_field_ut or world.total_field_ut,
    )
    limits = qc.Limits(**asdict(config.limits))
    capture = config.capture
    return _Station(
        kin,
        noise,
        limits,
        float(config.probe.sample_rate_hz),
        capture.samples_per_pose,
        capture.validation_samples_per_pose,
    )


# ---------------------------------------------------------------- list


@app.command("list")
def list_command(as_json: bool = JSON_OPTION) -> None:
    """The pose sets shipped with rig (usable by name in `[calibration]`)."""
    from procedures.posesets import available_pose_sets, load_pose_set

    with exits_on_error():
        sets = [load_pose_set(name) for name in available_pose_sets()]
    rows = [
        {
            "name": s.name,
            "poses": len(s),
            "roles": None if s.roles is None else {r: s.roles.count(r) for r in set(s.roles)},
            "description": s.description,
        }
        for s in sets
    ]
    if as_json:
        print_json(rows)
        return
    table = Table("name", "poses", "description", box=box.SIMPLE_HEAD, pad_edge=False)
    for row in rows:
        roles = row["roles"]
        count = (
            f"{roles.get('calibration', 0)} + {roles.get('validation', 0)}"
            if roles
            else str(row["poses"])
        )
        table.add_row(cell(row["name"]), cell(count), cell(row["description"]))
    console.print(table)


# ---------------------------------------------------------------- design


@app.command("design")
def design_command(
    out: Path = OUT_OPTION,
    name: str = typer.Option(None, "--name", help="The set's name (default: the file name)."),
    calibration_poses: int = typer.Option(
        10, "--calibration-poses", min=6, max=60, help="Calibration poses."
    ),
    validation_poses: int = typer.Option(
        8, "--validation-poses", min=0, max=60, help="Validation poses (0: none)."
    ),
    budget_s: float = typer.Option(
        None,
        "--budget-s",
        min=0.1,
        help="Stand time for the whole tour (moves, in position, sampling), s: the most "
        "informative design that fits.",
    ),
    samples: int = typer.Option(
        None,
        "--samples",
        min=1,
        max=100_000,
        help="Samples per calibration pose (default: capture.samples_per_pose).",
    ),
    validation_samples: int = typer.Option(
        None,
        "--validation-samples",
        min=1,
        max=100_000,
        help="Samples per validation pose (default: capture.validation_samples_per_pose).",
    ),
    criterion: str = typer.Option(
        "i", "--criterion", help="i: I-optimal (mean CRB of INC and AZ); d: D-optimal."
    ),
    starts: int = typer.Option(
        12, "--starts", min=1, max=1000, help="Random starts of each exchange."
    ),
    seed: int = typer.Option(0, "--seed", help="Random seed (the design is reproducible)."),
    grid_step_deg: float = typer.Option(
        15.0,
        "--grid-step-deg",
        min=5.0,
        max=90.0,
        help="Candidate poses every this many degrees of azimuth and toolface (inclination "
        "every 15°).",
    ),
    stand_geometry: bool = typer.Option(
        False,
        "--stand-geometry",
        help="The stand's geometry (axis tilts, encoder scales) estimated too, as rig "
        "qualify does: poses that determine it beside the coefficients (a qualification "
        "pose set, [qualification] poses).",
    ),
    check: bool = typer.Option(
        False,
        "--check",
        help="The intermediate check's pose set (rig check, [checks] poses): --calibration-"
        "poses poses for the check standard's view of the seat and the stand (calib.check), "
        "at --samples per pose (default: [checks] samples_per_pose); no validation poses.",
    ),
    station: Path = STATION_OPTION,
    speed: float = SPEED_OPTION,
    accel: float = ACCEL_OPTION,
    window: float = WINDOW_OPTION,
    inpos: float = INPOS_OPTION,
    acc_noise_mg: float = ACC_NOISE_OPTION,
    mag_noise_ut: float = MAG_NOISE_OPTION,
    stand_mdeg: float = STAND_NOISE_OPTION,
    as_json: bool = JSON_OPTION,
) -> None:
    """Choose calibration poses (I- or D-optimal on the joint model's Fisher information,
    traded against tour time) and validation poses (no blind direction), within the stand's
    travel, visited in one least-time tour from home; write them as a pose-set file."""
    config = load_station(station)
    if check:
        st = _station(config, speed, accel, window, inpos, acc_noise_mg, mag_noise_ut, stand_mdeg)
        _design_check(out, name, calibration_poses, samples or config.checks.samples_per_pose,
                      budget_s, starts, seed, grid_step_deg, config, st, as_json)
        return
    with exits_on_error():
        if criterion not in ("i", "d"):
            raise BadInput(f"--criterion: expected i or d, got {criterion!r}")
        if out.suffix != ".toml":
            raise BadInput(f"--out {out}: a pose-set file must end in .toml")
        set_name = out.stem if name is None else name
        if not set_name.strip():
            raise BadInput("--name: expected non-empty text")
        st = _station(config, speed, accel, window, inpos, acc_noise_mg, mag_noise_ut, stand_mdeg)
        sampling = design.Sampling(
            samples or st.samples_per_pose,
            validation_samples or st.validation_samples_per_pose,
            st.sample_rate_hz,
        )
        settings = design.DesignSettings(
            calibration_poses=calibration_poses,
            validation_poses=validation_poses,
            criterion=criterion,
            limits=st.limits,
            starts=starts,
            seed=seed,
            step_az_deg=grid_step_deg,
            step_tf_deg=grid_step_deg,
        )
        with Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            TimeElapsedColumn(),
            console=err_console,
            transient=True,
            disable=as_json,
        ) as progress:
            task = progress.add_task("designing", total=None)

            def report(stage: str, k: int, n: int) -> None:
                progress.update(task, description=f"designing ({stage})", completed=k, total=n)

            try:
                result = design.design(
                    st.kin, sampling, st.noise,
                    information.JointModel(stand_geometry=stand_geometry), settings, budget_s,
                    report,
                )
            except ValueError as exc:  # a budget no design meets, too few candidates
                raise BadInput(str(exc)) from exc
        from procedures.posesets import parse_pose_set

        made_with = (
            f"{calibration_poses} + {validation_poses} poses, criterion {criterion}"
            + (", with the stand's geometry" if stand_geometry else "")
            + f", seed {seed}, starts {starts}"
            + ("" if budget_s is None else f", budget {budget_s:g} s")
            + f"; axes {speed:g} °/s, {accel:g} °/s², in position {window * 1e3:g} mdeg for "
            f"{inpos:g} s; noise {st.noise.acc_g * 1e3:g} mg, {st.noise.mag_ut:g} µT per "
            f"sample, stand {st.noise.stand_deg * 1e3:g} mdeg; dip {st.noise.dip_deg:g}°"
        )
        body = pose_set_toml(set_name, result, sampling, made_with)
        parse_pose_set(body, str(out), set_name)  # what we write must load
        write_atomic(out, body)
    doc = _assessment_doc(set_name, str(out), result, sampling)
    if as_json:
        print_json(doc)
        return
    say("[green]wrote {}[/]", out, soft_wrap=True)
    _print_assessment(doc, result)


def _design_check(
    out: Path, name: str | None, poses: int, samples: int, budget_s: float | None,
    starts: int, seed: int, step_deg: float, config: StationConfig, st: _Station,
    as_json: bool,
) -> None:
    """`rig posesets design --check`: the check's poses (calib.check.design_check)."""
    from calib import check
    from procedures.posesets import parse_pose_set
    from rig.records.checks import limits

    with exits_on_error():
        if out.suffix != ".toml":
            raise BadInput(f"--out {out}: a pose-set file must end in .toml")
        set_name = out.stem if name is None else name
        with err_console.status("designing the check's poses", spinner="line"):
            try:
                found = check.design_check(st.kin, st.noise, limits(config), poses, samples,
                                           st.sample_rate_hz, budget_s, step_deg, starts, seed)
            except ValueError as exc:
                raise BadInput(str(exc)) from exc
        se = dict(zip(check.QUANTITY_NAMES, found.bound.se(), strict=True))
        notes = [
            "Made by `rig posesets design --check`: the check standard's poses, chosen for "
            "its view of the seat and the stand (calib.check: the seat's field and tilt, the "
            "stand's zero offsets and geometry, each against its [checks] limit) against "
            "tour time, visited in one least-time tour from home.",
            f"Stand time from home {found.time.total_s:.1f} s ({samples} samples per pose at "
            f"{st.sample_rate_hz:g} Hz).",
            "Cramér–Rao bound (1σ) at a clean station: the seat's field "
            f"{max(se[k] for k in check.QUANTITY_NAMES[:3]):.1f} nT per component, its tilt "
            f"{max(se['seat_tilt_y_deg'], se['seat_tilt_z_deg']):.4f}°, the axes' tilts "
            f"{max(se['stand_inclination_axis_tilt_deg'], se['stand_toolface_axis_tilt_deg']):.4f}°"
            ", the encoders' scales "
            f"{max(se[k] for k in check.QUANTITY_NAMES[10:]):.0f} ppm.",
            f"Designed with {poses} poses, seed {seed}, starts {starts}, grid {step_deg:g}°"
            + ("" if budget_s is None else f", budget {budget_s:g} s")
            + f"; noise {st.noise.acc_g * 1e3:g} mg, {st.noise.mag_ut:g} µT per sample, stand "
            f"{st.noise.stand_deg * 1e3:g} mdeg; dip {st.noise.dip_deg:g}°.",
        ]
        lines = ["# Pose set (rig-poseset/1; the format is described in procedures/posesets)."]
        for note in notes:
            lines += ["#", *(f"# {w}" for w in textwrap.wrap(note, 88))]
        lines += ["", f"name = {json.dumps(set_name, ensure_ascii=False)}",
                  f'description = "the intermediate check: {poses} poses in one tour of '
                  f'{found.time.total_s:.1f} s ({samples} samples)"', "", "poses = ["]
        for k, pose in enumerate(found.poses_deg, start=1):
            a, i, tf = (_number(float(x)) for x in pose)
            lines.append(f'  {{ id = "K{k:02d}", azimuth_deg = {a:>3}, inclination_deg = '
                         f"{i:>3}, toolface_deg = {tf:>3} }},")
        lines += ["]", "", "[design]", f"samples = {{ calibration = {samples} }}",
                  f"sample_rate_hz = {st.sample_rate_hz:g}", ""]
        body = "\n".join(lines)
        parse_pose_set(body, str(out), set_name)  # what we write must load
        write_atomic(out, body)
    doc = {"name": set_name, "file": str(out), "poses": found.poses_deg.tolist(),
           "samples": samples, "stand_time_s": found.time.total_s, "bound_se": se}
    if as_json:
        print_json(doc)
        return
    say("[green]wrote {}[/]: {} poses, {} s of stand time from home", out, poses,
        f"{found.time.total_s:.1f}", soft_wrap=True)
    for note in notes[2:3]:
        say("{}", note.removeprefix("Cramér–Rao bound (1σ) at a clean station: "),
            soft_wrap=True)


def _number(x: float) -> str:
    return str(round(x)) if abs(x - round(x)) < 1e-9 else f"{x:.3f}"


def pose_set_toml(
    name: str, result: design.Assessment, sampling: design.Sampling, made_with: str
) -> str:
    """The pose-set file of a design: roles in tour order, what it was designed for."""
    t, c = result.time, result.crb.outputs
    notes = [
        "Made by `rig posesets design`: calibration poses chosen for the joint model's "
        "Fisher information against tour time, validation poses against blind directions, "
        "all visited in one least-time tour from home (`rig posesets show` recomputes the "
        "figures).",
        f"Stand time from home {t.total_s:.1f} s: travel {t.travel_s:.1f} s, in position "
        f"{t.in_position_s:.1f} s, sampling {t.dwell_s:.1f} s ({sampling.calibration} / "
        f"{sampling.validation} samples per pose at {sampling.rate_hz:g} Hz).",
        f"Cramér–Rao bound (1σ) over the orientation space: INC max {c['inc'].max:.4f}°, "
        f"AZ max {c['az'].max:.4f}° (|INC| ≤ 80°).",
    ]
    if result.blind is not None:
        b = result.blind.outputs
        notes.append(
            "Worst error anywhere while every validation pose is within its limits "
            "(linearised): "
            + ", ".join(f"{k.upper()} {b[k].ratio:.1f}× its limit" for k in ("inc", "tf", "az"))
            + "."
        )
    notes.append(f"Designed with {made_with}.")
    lines = ["# Pose set (rig-poseset/1; the format is described in procedures/posesets)."]
    for note in notes:
        lines += ["#", *(f"# {w}" for w in textwrap.wrap(note, 88))]
    cal_k = val_k = 0
    pose_lines = []
    for pose, role in zip(result.poses_deg, result.roles, strict=True):
        if role == "calibration":
            cal_k += 1
            pid = f"C{cal_k:02d}"
        else:
            val_k += 1
            pid = f"V{val_k:02d}"
        a, i, tf = (_number(float(x)) for x in pose)
        pose_lines.append(
            f'  {{ id = "{pid}", role = "{role}", azimuth_deg = {a:>3}, '
            f"inclination_deg = {i:>3}, toolface_deg = {tf:>3} }},"
        )
    description = (
        f"{cal_k} calibration + {val_k} validation poses in one tour of {t.total_s:.1f} s "
        f"({sampling.calibration} / {sampling.validation} samples)"
    )
    lines += [
        "",
        f"name = {json.dumps(name, ensure_ascii=False)}",
        f"description = {json.dumps(description)}",
        "",
        "poses = [",
        *pose_lines,
        "]",
        "",
        "[design]",
        f"samples = {{ calibration = {sampling.calibration}, validation = {sampling.validation} }}",
        f"sample_rate_hz = {sampling.rate_hz:g}",
        "",
    ]
    return "\n".join(lines)


# ---------------------------------------------------------------- show


@app.command("show")
def show_command(
    pose_set: str = typer.Argument(..., help="A shipped pose set's name, or a .toml path."),
    validation: str = typer.Option(
        None,
        "--validation",
        help="A validation set visited after it (when the first file has no roles).",
    ),
    as_role: str = typer.Option(
        "calibration", "--as", help="The role of a file without roles: calibration or validation."
    ),
    samples: int = typer.Option(
        None,
        "--samples",
        min=1,
        help="Samples per calibration pose (default: the station's capture.samples_per_pose).",
    ),
    validation_samples: int = typer.Option(
        None,
        "--validation-samples",
        min=1,
        help="Samples per validation pose (default: capture.validation_samples_per_pose).",
    ),
    station: Path = STATION_OPTION,
    speed: float = SPEED_OPTION,
    accel: float = ACCEL_OPTION,
    window: float = WINDOW_OPTION,
    inpos: float = INPOS_OPTION,
    acc_noise_mg: float = ACC_NOISE_OPTION,
    mag_noise_ut: float = MAG_NOISE_OPTION,
    stand_mdeg: float = STAND_NOISE_OPTION,
    as_json: bool = JSON_OPTION,
) -> None:
    """What a pose set gives: the Cramér–Rao bound of INC/TF/AZ over the orientation space,
    the worst error a passing validation lets through (blind directions), how the poses
    cover the sensors' spheres, the tour time in the file's order against the least
    possible, and a picture of where the poses lie."""
    from procedures.posesets import ROLES, load_pose_set

    config = load_station(station)
    with exits_on_error():
        if as_role not in ROLES:
            raise BadInput(f"--as: expected calibration or validation, got {as_role!r}")
        first = load_pose_set(pose_set)
        if first.roles is not None and validation is not None:
            raise BadInput(
                f"{first.source}: holds both roles already; --validation is for files without"
            )
        ids = list(first.ids)
        poses = [first.as_array()]
        roles = list(first.roles) if first.roles is not None else [as_role] * len(first)
        designed = first.samples or {}
        if validation is not None:
            second = load_pose_set(validation)
            if second.roles is not None:
                second = second.role("validation")
            ids += list(second.ids)
            poses.append(second.as_array())
            roles += ["validation"] * len(second)
        st = _station(config, speed, accel, window, inpos, acc_noise_mg, mag_noise_ut, stand_mdeg)
        p = np.vstack(poses)
        outside = np.flatnonzero(~st.kin.reachable(p))
        if len(outside):
            k = int(outside[0])
            raise BadInput(
                f"pose {ids[k]}: inclination {p[k, 1]:g}° is outside the stand's travel "
                f"{st.kin.inclination.travel_deg}"
            )
        if "calibration" not in roles:
            raise BadInput(f"{first.source}: no calibration poses (use --as calibration)")
        sampling = design.Sampling(
            samples or st.samples_per_pose,
            validation_samples or st.validation_samples_per_pose,
            st.sample_rate_hz,
        )
        result = design.assess(p, tuple(roles), st.kin, sampling, st.noise, limits=st.limits)
    doc = _assessment_doc(first.name, first.source, result, sampling, ids)
    doc["designed_samples"] = designed or None
    if as_json:
        print_json(doc)
        return
    say("[bold]{}[/] — {} ({})", first.name, first.description, first.source, soft_wrap=True)
    if designed and (
        designed.get("calibration") != sampling.calibration
        or designed.get("validation") != sampling.validation
    ):
        say(
            "designed for {} / {} samples per pose; shown at {} / {} (the station's or the "
            "options')",
            designed.get("calibration", "—"),
            designed.get("validation", "—"),
            sampling.calibration,
            sampling.validation,
        )
    _print_assessment(doc, result)


# ---------------------------------------------------------------- shared output


def _assessment_doc(
    name: str,
    source: str,
    result: design.Assessment,
    sampling: design.Sampling,
    ids: list[str] | None = None,
) -> dict:
    t, best = result.time, result.best
    if ids is None:
        counters = {"calibration": 0, "validation": 0}
        ids = []
        for r in result.roles:
            counters[r] += 1
            ids.append(f"{r[0].upper()}{counters[r]:02d}")
    poses = [
        {
            "id": pid,
            "role": role,
            "azimuth_deg": float(p[0]),
            "inclination_deg": float(p[1]),
            "toolface_deg": float(p[2]),
            "move_s": move,
        }
        for pid, role, p, move in zip(ids, result.roles, result.poses_deg, t.moves, strict=True)
    ]
    return {
        "name": name,
        "source": source,
        "poses": poses,
        "counts": {r: result.roles.count(r) for r in ("calibration", "validation")},
        "samples": {
            "calibration": sampling.calibration,
            "validation": sampling.validation,
            "rate_hz": sampling.rate_hz,
        },
        "tour": {
            "total_s": t.total_s,
            "travel_s": t.travel_s,
            "in_position_s": t.in_position_s,
            "sampling_s": t.dwell_s,
            "least_moves_s": best.moves_s,
            "least_total_s": best.moves_s + t.dwell_s,
            "least_exact": best.exact,
        },
        "crb_deg": result.crb.to_dict(),
        "blind": None if result.blind is None else result.blind.to_dict(),
        "coverage_deg": result.coverage,
    }


_LABELS = {q.key: q.label for q in QUANTITIES}


def _value(x: float | None, unit: str) -> str:
    if x is None or not np.isfinite(x):
        return "unbounded"
    if unit == "°":
        return f"{x:.4f}°"
    return f"{x:.2e} {unit}" if unit == "g" else f"{100 * x:.4f} %"


def _print_assessment(doc: dict, result: design.Assessment) -> None:
    t = doc["tour"]
    c, s = doc["counts"], doc["samples"]
    say(
        "{} calibration + {} validation poses, {} / {} samples per pose at {} Hz",
        c["calibration"],
        c["validation"],
        s["calibration"],
        s["validation"],
        f"{s['rate_hz']:g}",
    )
    gap = t["total_s"] - t["least_total_s"]
    say(
        "stand time from home in this order: [bold]{} s[/] (travel {} s, in position {} s, "
        "sampling {} s); least possible: {} s ({}){}",
        f"{t['total_s']:.1f}",
        f"{t['travel_s']:.1f}",
        f"{t['in_position_s']:.1f}",
        f"{t['sampling_s']:.1f}",
        f"{t['least_total_s']:.1f}",
        "exact" if t["least_exact"] else "best order found",
        "" if gap < 0.05 else f" — {gap:.1f} s to gain by reordering",
    )
    say("\n[bold]Cramér–Rao bound[/] (1σ) over the orientation space (TF, AZ: |INC| ≤ 80°)")
    table = Table("", "rms", "max", "worst at (AZ, INC, TF)", box=box.SIMPLE_HEAD, pad_edge=False)
    for key, label in _LABELS.items():
        b = doc["crb_deg"][key]
        unit = information.OUTPUT_UNITS[key]
        table.add_row(
            label, _value(b["rms"], unit), _value(b["max"], unit), _where(b["worst_pose_deg"])
        )
    console.print(table)
    if result.crb.rank_deficient:
        say("[red]the calibration poses leave a parameter of the joint model undetermined[/]")
    if doc["blind"] is not None:
        say(
            "[bold]Blind directions[/]: the largest error anywhere while every validation "
            "pose passes (linearised)"
        )
        table = Table(
            "", "worst error", "× limit", "at (AZ, INC, TF)", box=box.SIMPLE_HEAD, pad_edge=False
        )
        for key, label in _LABELS.items():
            b = doc["blind"][key]
            ratio = b["over_limit"]
            worst = _value(b["worst"], information.OUTPUT_UNITS[key])
            table.add_row(
                label,
                worst if ratio is not None else f"[red]{worst}[/]",
                "—" if ratio is None else f"{ratio:.1f}",
                _where(b["pose_deg"]),
            )
        console.print(table)
        if result.blind is not None and result.blind.blind:
            say(
                "[red]blind: no validation measurement sees some error of {}[/]",
                ", ".join(_LABELS[k] for k in result.blind.blind),
            )
    cov = doc["coverage_deg"]
    say(
        "coverage: every gravity direction in the probe frame within {}° of a calibration "
        "pose's, every field direction within {}°",
        f"{cov['gravity_gap_deg']:.0f}",
        f"{cov['field_gap_deg']:.0f}",
    )
    say("\n[bold]Where the poses lie[/] (inclination by azimuth)")
    console.print(picture(result.poses_deg, result.roles), highlight=False, markup=False)
    table = Table(
        "#", "id", "role", "AZ", "INC", "TF", "move s", box=box.SIMPLE_HEAD, pad_edge=False
    )
    for k, p in enumerate(doc["poses"], start=1):
        table.add_row(
            str(k),
            cell(p["id"]),
            p["role"],
            f"{p['azimuth_deg']:g}",
            f"{p['inclination_deg']:g}",
            f"{p['toolface_deg']:g}",
            f"{p['move_s']:.2f}",
        )
    console.print(table)


def _where(pose: list[float]) -> str:
    return "(" + ", ".join(f"{x:g}" for x in pose) + ")"


def picture(poses_deg: np.ndarray, roles: tuple[str, ...], step_deg: float = 15.0) -> str:
    """Where the poses lie: inclination (rows, +90° at the top) by azimuth (columns);
    C calibration, V validation, a digit where several share a cell."""
    n_cols = round(360.0 / step_deg)
    rows = np.arange(90.0, -90.0 - 1e-9, -step_deg)
    cells: dict[tuple[int, int], list[str]] = {}
    for (a, i, _), role in zip(poses_deg, roles, strict=True):
        col = round((a % 360.0) / step_deg) % n_cols
        row = int(np.argmin(np.abs(rows - i)))
        cells.setdefault((row, col), []).append("C" if role == "calibration" else "V")
    header = "INC\\AZ  " + "".join(f"{int(a):<6d}" for a in np.arange(0, 360, 6 * step_deg))
    lines = [header]
    for r, inc in enumerate(rows):
        marks = []
        for col in range(n_cols):
            here = cells.get((r, col), [])
            marks.append("·" if not here else here[0] if len(here) == 1 else str(min(len(here), 9)))
        lines.append(f"{inc:+5.0f}   " + "".join(m.ljust(1) for m in marks))
    lines.append("        C calibration, V validation, a digit: poses sharing a cell")
    return "\n".join(lines)
