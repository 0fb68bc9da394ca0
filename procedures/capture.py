"""Capture: move the probe through a tour of poses and record the averaged readings.

One tour visits every pose of the run, each with its role (``procedures.tour``): an EOL
takes its calibration and its validation poses in one visit of the stand. For each pose:
move (all axes together) and wait in position; start the probe's stream (nothing taken
before it is used: the driver drops every sample up to the probe's latest one once the
stream is on); average a window of the role's samples (``capture.samples_per_pose``,
``capture.validation_samples_per_pose``). Stillness is judged inside the window (its two
halves agree within the noise); only when the data show movement is there a separate
settle wait (two settle windows that agree, at most ``capture.settle_max_s``), and the
window is taken again. A window may miss up to ``capture.max_drop_fraction`` of its
samples (a missing sample does not bias a still pose). A pose that is not clean — moved,
too many drops, the stand moved — is retried (``capture.retries_per_pose``), else the step
fails naming the pose. Each pose is appended to its role's captures file at once, so a
crash loses at most the pose in progress. The stand time goes to ``moves``,
``in_position``, ``settling`` and ``sampling``; the rest of the run is ``host``.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import math
from dataclasses import dataclass

import numpy as np

from calib import tour as kinematic
from calib.distributions import norm, t
from calib.frames import Pose, wrap_deg
from calib.noise import variance_factor
from procedures.posesets import PoseSet, load_pose_set
from procedures.tour import CALIBRATION, VALIDATION, Stop, file_tour, plan_tour, pose_array
from rig.captures import CaptureLog, CaptureRow, Captures, SampleLog
from rig.devices import SampleBlock, SampleStream
from rig.errors import BadInput, DeviceError
from rig.runner import Context, Step
from rig.station import stand_endpoint

# Two windows whose means differ by more than this many standard errors are "moving".
# Six channels are tested at once, so 4σ keeps false alarms on a still probe below 0.04 %
# — for errors known exactly. They are estimated from the windows' own samples, so the
# limit is Student's t at the same probability (``still_limit``): 4.4σ for windows of 25
# samples, 7.6σ for 5 (at 4σ, a still probe's 10-sample window "moved" 2 % of the time).
STILL_SIGMAS = 4.0
# The noise of a mean never goes below INTEGER16 quantisation (a still probe may read one
# constant value for a whole window).
QUANTISATION_COUNTS = 1.0 / math.sqrt(12.0)
# The stand's read-back may move by less than its in-position window (10 mdeg on the RS-3).
STAND_STILL_DEG = 0.01
# Stillness is judged from the halves of a window: at least two samples in each.
MIN_WINDOW_SAMPLES = 4
# The probe's temperature rate is judged over at least this much clock time (its raw
# resolution is 0.01 °C: over 30 s that is 0.02 °C/min).
THERMAL_POLL_S = 5.0  # clock seconds between the windows of a thermal wait
THERMAL_SPAN_S = 30.0
# Where each role's captures go (the file names of the records).
FILES = {
    CALIBRATION: ("captures.csv", "samples.csv"),
    VALIDATION: ("validation.csv", "validation-samples.csv"),
}


class CaptureFailed(DeviceError):
    """A pose could not be captured cleanly within its retries."""


@dataclass(frozen=True)
class Stillness:
    still: bool
    worst_sigmas: float  # the largest difference of means, in standard errors
    limit_sigmas: float = math.inf  # still up to this (``still_limit`` of the windows)

    def moved(self) -> str:
        """What a window that is not still says of itself."""
        return f"readings moved during the window ({self.worst_sigmas:.1f} σ, limit " \
               f"{self.limit_sigmas:.1f} σ)"


@functools.cache
def still_limit(dof: int) -> float:
    """The difference of two means, in standard errors estimated with ``dof`` degrees of
    freedom, that a still probe exceeds as rarely as an exact normal one exceeds
    ``STILL_SIGMAS``."""
    return float(t.isf(norm.sf(STILL_SIGMAS), dof))


def stillness(first: SampleBlock, second: SampleBlock) -> Stillness:
    """Do two consecutive windows of samples agree, channel by channel, within the noise?"""
    if min(len(first), len(second)) < 2:
        return Stillness(False, math.inf)  # too few samples to tell
    a = np.hstack([first.acc, first.mag])
    b = np.hstack([second.acc, second.mag])
    # each mean's error with its samples' correlation (a vibrating probe is still), the
    # correlation judged about each half's own trend (a drift is movement, not noise)
    fa, fb = (np.repeat([variance_factor(_detrended(x.acc)), variance_factor(_detrended(x.mag))],
                        3) for x in (first, second))
    var = a.var(axis=0, ddof=1) * fa / len(a) + b.var(axis=0, ddof=1) * fb / len(b)
    se = np.sqrt(var + 2 * QUANTISATION_COUNTS**2 / min(len(a), len(b)))
    worst = float(np.max(np.abs(a.mean(axis=0) - b.mean(axis=0)) / se))
    limit = still_limit(len(a) + len(b) - 2)
    return Stillness(worst <= limit, worst, limit)


def _detrended(x: np.ndarray) -> np.ndarray:
    """Samples (n, k) less each column's least-squares line."""
    t = np.arange(len(x), dtype=float)
    if len(x) < 3:
        return x
    coef = np.polyfit(t, x, 1)
    return x - (np.outer(t, coef[0]) + coef[1])


def window_stillness(block: SampleBlock) -> Stillness:
    """Is one averaging window still within itself (its two halves agree)?"""
    if len(block) < MIN_WINDOW_SAMPLES:
        return Stillness(False, math.inf)  # too few samples to tell
    half = len(block) // 2
    return stillness(_slice(block, 0, half), _slice(block, half, len(block)))


def _slice(block: SampleBlock, start: int, stop: int) -> SampleBlock:
    return SampleBlock(
        counter=block.counter[start:stop],
        acc=block.acc[start:stop],
        mag=block.mag[start:stop],
        temperature_c=block.temperature_c[start:stop],
        host_time_s=block.host_time_s[start:stop],
        dropped=0,
    )


def wait_until_still(ctx: Context, samples: SampleStream) -> tuple[bool, float]:
    """Read settle windows until two in a row agree, or the maximum wait has passed.
    Returns (settled, seconds waited)."""
    cfg = ctx.config.capture
    if cfg.settle_max_s == 0:
        return True, 0.0  # settle detection switched off: in position is enough
    started = ctx.clock.now()
    previous = samples.read(cfg.settle_window_samples)
    while True:
        ctx.check_cancel()
        current = samples.read(cfg.settle_window_samples)
        waited = ctx.clock.now() - started
        if stillness(previous, current).still:
            return True, waited
        if waited >= cfg.settle_max_s:
            return False, waited
        previous = current


def pose_set_digest(pose_set: PoseSet) -> str:
    """Which poses a set has, as a SHA-256 of their ids and angles in the set's order
    (the same poses give the same digest whatever file or name they came from; the order
    a run visited them in is its capture step's ``tour``)."""
    rows = [[pid, p.azimuth_deg, p.inclination_deg, p.toolface_deg] for pid, p in pose_set]
    return hashlib.sha256(json.dumps(rows).encode()).hexdigest()


def note_stand(ctx: Context) -> None:
    """Record which stand the run used (map, firmware, where it is reached), once."""
    if "stand" in ctx.files.record:
        return
    stand_map = ctx.config.stand.map
    ctx.files.record["stand"] = {
        "map": stand_map if isinstance(stand_map, str) else stand_map.get("name", "custom"),
        "firmware": ctx.need_stand().status().firmware,
        "endpoint": stand_endpoint(ctx.config),
        "device_id": ctx.config.stand.device_id,
    }


def confirm_seated(ctx: Context) -> None:
    """With ``[operator] confirm_seated``: before the stand first moves in a run, the
    operator confirms the probe is seated and clamped."""
    if not ctx.config.operator.confirm_seated or ctx.results.get("seated"):
        return
    ctx.ask(
        "Seat the probe in the fixture, close the clamp, then confirm", ("seated",),
        key="seat-probe",
    )
    ctx.results["seated"] = True


def ensure_homed(ctx: Context) -> None:
    stand = ctx.need_stand()
    if all(axis.homed for axis in stand.status().axes):
        return
    ctx.emit("message", text="homing the stand")
    started = ctx.clock.now()
    stand.home(ctx.cancel)
    ctx.add_time("homing", ctx.clock.now() - started)


def check_travel(ctx: Context, *pose_sets: PoseSet) -> None:
    """Refuse a pose the stand cannot reach before anything moves."""
    stand = ctx.need_stand()
    for pose_set in pose_sets:
        for pid, pose in pose_set:
            try:
                stand.check_travel(pose)
            except BadInput as exc:
                raise BadInput(f"pose set {pose_set.source}, pose {pid}: {exc}") from exc


def temperature_rate_c_per_min(times_s: list[float], temps_c: list[float]) -> float | None:
    """The least-squares slope of the temperature over the last ``THERMAL_SPAN_S`` of
    clock time (°C per minute), None while less than that has been seen."""
    t, y = np.asarray(times_s, float), np.asarray(temps_c, float)
    if len(t) < 2 or t[-1] - t[0] < THERMAL_SPAN_S:
        return None
    keep = t >= t[-1] - THERMAL_SPAN_S
    keep[-2:] = True
    slope = np.polyfit(t[keep], y[keep], 1)[0] if np.ptp(t[keep]) > 0 else 0.0
    return float(slope * 60.0)


def wait_for_temperature(ctx: Context, step: Step, before: str, rate: float) -> None:
    """The probe's temperature moves faster than ``capture.max_temperature_rate_c_per_min``:
    read its samples until it does not, within what is left of the run's thermal budget
    (``capture.thermal_wait_max_s``); recorded in the step's ``thermal_waits``."""
    cfg = ctx.config.capture
    data = step.record["data"]
    left = cfg.thermal_wait_max_s - sum(w["waited_s"] for w in data.get("thermal_waits", []))
    if left <= 0:
        _warn_unsettled(ctx, before, rate, cfg.max_temperature_rate_c_per_min, None)
        return
    ctx.emit("message", text=f"the probe's temperature moves {rate:+.2f} °C/min: waiting "
                             f"(at most {left:.0f} s) before pose {before}")
    started = ctx.clock.now()
    times: list[float] = []
    temps: list[float] = []
    now_rate: float | None = rate
    probe = ctx.need_probe()
    while True:
        ctx.check_cancel()
        block = probe.capture(cfg.settle_window_samples)
        if len(block):
            times.append(float(np.mean(block.host_time_s)))
            temps.append(float(np.mean(block.temperature_c)))
        measured = temperature_rate_c_per_min(times, temps)
        now_rate = measured if measured is not None else now_rate
        waited = ctx.clock.now() - started
        if measured is not None and abs(measured) <= cfg.max_temperature_rate_c_per_min:
            break
        if waited >= left:
            break
        # the temperature moves slowly: a window this often tells its rate as well as
        # every sample would, at a small part of the probe's traffic
        pause_until = ctx.clock.now() + min(THERMAL_POLL_S, left - waited)
        while (now := ctx.clock.now()) < pause_until:
            ctx.check_cancel()
            ctx.clock.sleep(min(pause_until - now, 1.0))
    ctx.add_time("settling", waited)
    settled = now_rate is not None and abs(now_rate) <= cfg.max_temperature_rate_c_per_min
    data.setdefault("thermal_waits", []).append({
        "before_pose": before, "rate_c_per_min": rate, "waited_s": round(waited, 3),
        "rate_after_c_per_min": now_rate, "settled": settled,
    })
    if not settled:
        _warn_unsettled(ctx, before, now_rate, cfg.max_temperature_rate_c_per_min, waited)


def _warn_unsettled(
    ctx: Context, before: str, rate: float | None, limit: float, waited: float | None
) -> None:
    """The run's warning that the probe was captured still warming (the thermal wait ran
    out): the run record's ``warnings`` and the certificate's conditions say so, and the
    fit carries the warm-up in its uncertainty (calib.excess)."""
    ended = ("no thermal wait was left" if waited is None
             else f"the thermal wait ended after {waited:.0f} s")
    moving = "" if rate is None else f" {rate:+.2f} °C/min"
    warning = (f"captured while the probe's temperature still moved{moving} (limit "
               f"{limit:g} °C/min) from pose {before} on: {ended} unsettled; its warm-up is "
               "in the captures and in their uncertainty")
    warnings = ctx.files.record.setdefault("warnings", [])
    if not any(w.startswith("captured while the probe's temperature") for w in warnings):
        warnings.append(warning)
        ctx.emit("message", text=warning)


def samples_for(ctx: Context, role: str) -> int:
    """How many samples a pose of this role averages."""
    cfg = ctx.config.capture
    return cfg.validation_samples_per_pose if role == VALIDATION else cfg.samples_per_pose


def capture_pose(
    ctx: Context, step: Step, pid: str, pose: Pose, samples: int | None = None
) -> tuple[CaptureRow, SampleBlock]:
    """One pose (``samples`` per window, default the calibration's), retried when its window
    is not clean: its row and its samples."""
    stand, probe, clock = ctx.need_stand(), ctx.need_probe(), ctx.clock
    cfg = ctx.config.capture
    n = cfg.samples_per_pose if samples is None else samples
    problems: list[str] = []
    for attempt in range(cfg.retries_per_pose + 1):
        ctx.check_cancel()
        ctx.check_budget()
        readback = stand.move_to(pose, ctx.cancel)
        move = stand.last_move
        if move is not None:
            ctx.add_time("moves", move.travel_s)
            ctx.add_time("in_position", move.in_position_s)
            ctx.count_move(move.requests)
        settled = True
        with probe.stream() as stream:
            t0 = clock.now()
            block = stream.read(n)
            window = window_stillness(block)
            if window.still or len(block) < MIN_WINDOW_SAMPLES:
                ctx.add_time("sampling", clock.now() - t0)
            else:  # the data show movement: settle, then take the window again
                settled, _ = wait_until_still(ctx, stream)
                t1 = clock.now()
                ctx.add_time("settling", t1 - t0)
                block = stream.read(n)
                window = window_stillness(block)
                ctx.add_time("sampling", clock.now() - t1)
        after = stand.read_pose()
        problems = window_problems(ctx, block, n, window, settled)
        moved = max(
            abs(wrap_deg(after.azimuth_deg - readback.azimuth_deg)),
            abs(after.inclination_deg - readback.inclination_deg),
            abs(wrap_deg(after.toolface_deg - readback.toolface_deg)),
        )
        if moved > STAND_STILL_DEG:
            problems.append(f"the stand moved {moved:.3f}° during the window")
        if not problems:
            # the read-back after the window: at in-position the stand still rings (a few
            # mdeg, signed by the move's direction, so a bias); by the window's end it has
            # died away, and the window's mean is where the stand came to rest
            return CaptureRow.from_block(pid, after, block), block
        step.record["data"].setdefault("retries", []).append(
            {"pose": pid, "attempt": attempt + 1, "problems": problems}
        )
        ctx.emit("message", text=f"pose {pid}: {'; '.join(problems)}; retrying")
    raise CaptureFailed(
        f"pose {pid} ({pose}): {'; '.join(problems)} — still after "
        f"{cfg.retries_per_pose + 1} attempts"
    )


def window_problems(
    ctx: Context, block: SampleBlock, n: int, window: Stillness, settled: bool
) -> list[str]:
    """What makes a window of ``n`` sample periods unfit to average (empty: fit)."""
    cfg = ctx.config.capture
    problems = []
    if not settled:
        problems.append(f"readings not still after {cfg.settle_max_s:g} s")
    if block.dropped > cfg.max_drop_fraction * n:
        problems.append(
            f"{block.dropped} of {n} samples dropped (more than "
            f"{cfg.max_drop_fraction:.0%}, capture.max_drop_fraction)"
        )
    if len(block) < MIN_WINDOW_SAMPLES:
        problems.append(f"only {len(block)} samples arrived")
    elif not window.still:
        problems.append(window.moved())
    return problems


def capture_tour(
    ctx: Context,
    step: Step,
    stops: tuple[Stop, ...],
    files: dict[str, tuple[str, str]] = FILES,
    samples: int | None = None,
) -> None:
    """Capture every stop of a tour into its role's file of this run (``files``: role →
    captures file, samples file; and, with ``capture.keep_samples``, every raw sample
    beside it), reporting progress. ``samples``: per pose, instead of the role's."""
    n = len(stops)
    started = ctx.clock.now()
    roles = sorted({s.role for s in stops}, key=(CALIBRATION, VALIDATION).index)
    step.record["data"].update(
        poses=n,
        roles={r: sum(s.role == r for s in stops) for r in roles},
        tour=[[s.role, s.pose_id] for s in stops],
    )
    rate = getattr(ctx.need_probe(), "sample_rate_hz", None)
    start = ctx.need_stand().read_pose()
    keep = ctx.config.capture.keep_samples
    temps: list[float | None] = []
    with contextlib.ExitStack() as stack:
        logs = {r: stack.enter_context(CaptureLog(ctx.files.path(files[r][0]))) for r in roles}
        raw = {
            r: stack.enter_context(SampleLog(ctx.files.path(files[r][1]))) if keep else None
            for r in roles
        }
        seen_t: list[float] = []
        seen_c: list[float] = []
        limit = ctx.config.capture.max_temperature_rate_c_per_min
        for k, stop in enumerate(stops, start=1):
            _progress(ctx, step, started, k - 1, n, stop)
            warming = temperature_rate_c_per_min(seen_t, seen_c)
            if limit > 0 and warming is not None and abs(warming) > limit:
                wait_for_temperature(ctx, step, stop.pose_id, warming)
                seen_t, seen_c = [], []  # judged afresh from here
            n_samples = samples or samples_for(ctx, stop.role)
            row, block = capture_pose(ctx, step, stop.pose_id, stop.pose, n_samples)
            if row.temperature_c is not None and row.t_start is not None:
                seen_t.append((row.t_start + (row.t_end or row.t_start)) / 2)
                seen_c.append(row.temperature_c)
            temps.append(row.temperature_c)
            logs[stop.role].append(row)
            if raw[stop.role] is not None:
                raw[stop.role].append(stop.pose_id, block)
            _progress(ctx, step, started, k, n, stop)
    for r in roles:
        step.measure(f"{r}_poses_captured", sum(s.role == r for s in stops), "poses")
    known = [t for t in temps if t is not None]
    if known:  # how far the probe's temperature moved over the captures
        step.measure("temperature_span_c", round(max(known) - min(known), 3), "°C")
    if rate:
        _kinematic_bound(ctx, step, stops, start, rate, samples)


def _kinematic_bound(
    ctx: Context, step: Step, stops: tuple[Stop, ...], start: Pose, rate_hz: float,
    samples: int | None = None,
) -> None:
    """The least stand time of these poses in this order (calib.tour: trapezoid moves at the
    stand's speed and acceleration, its in-position window and time, the samples)."""
    dwell = [(samples or samples_for(ctx, s.role)) / rate_hz for s in stops]
    bound = kinematic.tour_time(
        pose_array([s.pose for s in stops]), ctx.need_stand().kinematics(), dwell,
        pose_array([start])[0],
    )
    step.measure("kinematic_bound_s", round(bound.total_s, 3), "s")
    summary = ctx.files.record["summary"]
    summary["kinematic_bound_s"] = round(summary.get("kinematic_bound_s", 0.0) + bound.total_s, 3)


def _progress(ctx: Context, step: Step, started: float, done: int, n: int, stop: Stop) -> None:
    """Pose ``done`` of ``n``; time left in clock seconds (what the stand needs) and in wall
    seconds (what the operator waits), from the average time per pose so far."""
    eta_s = None if done == 0 else (ctx.clock.now() - started) / done * (n - done)
    ctx.emit(
        "progress", step=step.name, k=done, n=n, pose=stop.pose_id, role=stop.role,
        eta_s=eta_s, eta_wall_s=None if eta_s is None else eta_s / ctx.clock.scale,
    )


def pose_set_names(ctx: Context) -> dict[str, str]:
    """The station's pose set of each role ([calibration])."""
    return {
        CALIBRATION: ctx.config.calibration.calibration_poses,
        VALIDATION: ctx.config.calibration.validation_poses,
    }


def pose_sets(
    ctx: Context, *roles: str, names: dict[str, str] | None = None
) -> dict[str, PoseSet]:
    """The pose sets of these roles (``names``: role → set; default the station's), checked
    against the stand's travel."""
    names = names or pose_set_names(ctx)
    sets = {role: load_pose_set(names[role], role) for role in roles}
    check_travel(ctx, *sets.values())
    return sets


def plan(
    ctx: Context, sets: dict[str, PoseSet], names: dict[str, str] | None = None
) -> tuple[Stop, ...]:
    """The tour of these sets (``names``: the set of each role, as for ``pose_sets``) from
    where the stand is: a pose-set file that holds them all (with roles) gives its own
    order; otherwise it is planned with the stand's kinematics."""
    stand = ctx.need_stand()
    start = stand.read_pose()
    names = names or pose_set_names(ctx)
    if len({names[role] for role in sets}) == 1:
        whole = load_pose_set(names[next(iter(sets))])
        if whole.roles is not None:
            return file_tour(whole, tuple(sets), stand.kinematics(), start)
    return plan_tour(sets, stand.kinematics(), start)


def capture_sets(
    ctx: Context, step: Step, sets: dict[str, PoseSet],
    files: dict[str, tuple[str, str]] = FILES,
) -> None:
    """Capture every pose of these sets (role → set) in one tour from where the stand is
    once homed (the operator confirming the probe is seated first, if asked to), into
    ``files`` (role → captures file, samples file)."""
    confirm_seated(ctx)
    ensure_homed(ctx)
    note_stand(ctx)
    info = {
        role: {
            "pose_set": pose_set.name, "source": pose_set.source, "poses_planned": len(pose_set),
            "pose_set_sha256": pose_set_digest(pose_set),
        }
        for role, pose_set in sets.items()
    }
    ctx.results["pose_sets"] = info
    step.record["data"].update(info[next(iter(info))], pose_sets=info)
    capture_tour(ctx, step, plan(ctx, sets), files)


def capture(ctx: Context) -> None:
    """Capture the calibration pose set into captures.csv."""
    sets = pose_sets(ctx, CALIBRATION)
    with ctx.step("capture") as step:
        capture_sets(ctx, step, sets)


def capture_all(ctx: Context) -> None:
    """Capture the calibration and the validation poses in one tour (captures.csv and
    validation.csv); verify then judges the validation captures after the fit."""
    sets = pose_sets(ctx, CALIBRATION, VALIDATION)
    with ctx.step("capture") as step:
        capture_sets(ctx, step, sets)
    ctx.results["validation_captured"] = ctx.files.path(FILES[VALIDATION][0])


NOISIER = 1.5  # a window's standard error this many times the tour's median: an outlier


def noisier_than_the_tour(caps: Captures) -> set[str]:
    """The poses whose window mean is noisier, for either sensor, than NOISIER times the
    median of the tour's windows (a stand still ringing, a knock: not the probe)."""
    out: set[str] = set()
    for sigma in (caps.acc_sigma_counts(), caps.mag_sigma_counts()):
        if sigma is None:
            continue
        se = np.linalg.norm(sigma, axis=1)
        out |= {p for p, s in zip(caps.pose_ids, se, strict=True)
                if s > NOISIER * float(np.median(se))}
    return out


def recapture(ctx: Context, step: Step, pose_set: PoseSet, ids: list[str], filename: str,
              role: str = CALIBRATION) -> None:
    """Capture the poses ``ids`` of ``pose_set`` (of ``role``) again — the fit named them
    inconsistent, or their windows left the verification too uncertain — in the least-time
    order from where the stand is, into ``filename`` of this run; their rows take the place
    of the first captures."""
    poses = dict(pose_set.poses)
    stand = ctx.need_stand()
    subset = PoseSet(
        pose_set.name, pose_set.description, tuple((pid, poses[pid]) for pid in ids),
        pose_set.source,
    )
    stops = plan_tour({role: subset}, stand.kinematics(), stand.read_pose())
    started = ctx.clock.now()
    with CaptureLog(ctx.files.path(filename)) as log:
        for k, stop in enumerate(stops, start=1):
            _progress(ctx, step, started, k - 1, len(stops), stop)
            row, _ = capture_pose(ctx, step, stop.pose_id, stop.pose, samples_for(ctx, role))
            log.append(row)
            _progress(ctx, step, started, k, len(stops), stop)
