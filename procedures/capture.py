"""Capture: move the probe through a pose set and record the averaged readings.

For each pose: move (all axes together) and wait in position; wait until the probe's
own readings are still (settle detection from the data, up to a maximum wait); average a
window of samples; check the window (no dropped samples, no movement in the data or on
the stand) and retry the pose once if it is not clean; append the pose to the captures
file at once, so a crash loses at most the pose in progress.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
from dataclasses import dataclass

import numpy as np

from calib.frames import Pose, wrap_deg
from procedures.posesets import PoseSet, load_pose_set
from rig.captures import CaptureLog, CaptureRow, SampleLog
from rig.devices import SampleBlock, SampleStream
from rig.errors import BadInput, DeviceError
from rig.runner import Context, Step
from rig.stand.driver import endpoint

# Two windows whose means differ by more than this many standard errors are "moving".
# Six channels are tested at once, so 4σ keeps false alarms on a still probe below 0.04 %.
STILL_SIGMAS = 4.0
# The noise of a mean never goes below INTEGER16 quantisation (a still probe may read one
# constant value for a whole window).
QUANTISATION_COUNTS = 1.0 / math.sqrt(12.0)
# The stand's read-back may move by less than its in-position window (10 mdeg on the RS-3).
STAND_STILL_DEG = 0.01


class CaptureFailed(DeviceError):
    """A pose could not be captured cleanly within its retries."""


@dataclass(frozen=True)
class Stillness:
    still: bool
    worst_sigmas: float  # the largest difference of means, in standard errors


def stillness(first: SampleBlock, second: SampleBlock) -> Stillness:
    """Do two consecutive windows of samples agree, channel by channel, within the noise?"""
    a = np.hstack([first.acc, first.mag])
    b = np.hstack([second.acc, second.mag])
    var = a.var(axis=0, ddof=1) / len(a) + b.var(axis=0, ddof=1) / len(b)
    se = np.sqrt(var + 2 * QUANTISATION_COUNTS**2 / min(len(a), len(b)))
    worst = float(np.max(np.abs(a.mean(axis=0) - b.mean(axis=0)) / se))
    return Stillness(worst <= STILL_SIGMAS, worst)


def window_stillness(block: SampleBlock) -> Stillness:
    """Is one averaging window still within itself (its two halves agree)?"""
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
    """Which poses were visited, as a SHA-256 of their ids and angles in visiting order
    (the same poses give the same digest whatever file or name they came from)."""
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
        "endpoint": endpoint(ctx.config.stand),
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


def capture_pose(
    ctx: Context, step: Step, pid: str, pose: Pose
) -> tuple[CaptureRow, SampleBlock]:
    """One pose, retried on dropped samples or movement: its row and its samples."""
    stand, probe, clock = ctx.need_stand(), ctx.need_probe(), ctx.clock
    cfg = ctx.config.capture
    problems: list[str] = []
    for attempt in range(cfg.retries_per_pose + 1):
        ctx.check_cancel()
        t0 = clock.now()
        readback = stand.move_to(pose, ctx.cancel)
        t1 = clock.now()
        ctx.add_time("moves", t1 - t0)
        with probe.stream() as samples:
            settled, _ = wait_until_still(ctx, samples)
            t2 = clock.now()
            ctx.add_time("settling", t2 - t1)
            block = samples.read(cfg.samples_per_pose)
            ctx.add_time("sampling", clock.now() - t2)
        after = stand.read_pose()
        problems = []
        if not settled:
            problems.append(f"readings not still after {cfg.settle_max_s:g} s")
        if block.dropped:
            problems.append(f"{block.dropped} samples dropped")
        window = window_stillness(block)
        if not window.still:
            problems.append(f"readings moved during the window ({window.worst_sigmas:.1f} σ)")
        moved = max(
            abs(wrap_deg(after.azimuth_deg - readback.azimuth_deg)),
            abs(after.inclination_deg - readback.inclination_deg),
            abs(wrap_deg(after.toolface_deg - readback.toolface_deg)),
        )
        if moved > STAND_STILL_DEG:
            problems.append(f"the stand moved {moved:.3f}° during the window")
        if not problems:
            return CaptureRow.from_block(pid, readback, block), block
        step.record["data"].setdefault("retries", []).append(
            {"pose": pid, "attempt": attempt + 1, "problems": problems}
        )
        ctx.emit("message", text=f"pose {pid}: {'; '.join(problems)}; retrying")
    raise CaptureFailed(
        f"pose {pid} ({pose}): {'; '.join(problems)} — still after "
        f"{cfg.retries_per_pose + 1} attempts"
    )


def capture_pose_set(
    ctx: Context, step: Step, pose_set: PoseSet, filename: str, samples_file: str
) -> None:
    """Capture every pose of a set into ``filename`` of this run (and, with
    ``capture.keep_samples``, every raw sample into ``samples_file``), reporting progress."""
    confirm_seated(ctx)
    ensure_homed(ctx)
    n = len(pose_set)
    started = ctx.clock.now()
    step.record["data"].update(
        pose_set=pose_set.name, source=pose_set.source, poses_planned=n,
        pose_set_sha256=pose_set_digest(pose_set),
    )
    note_stand(ctx)
    keep = ctx.config.capture.keep_samples
    with contextlib.ExitStack() as files:
        log = files.enter_context(CaptureLog(ctx.files.path(filename)))
        samples = files.enter_context(SampleLog(ctx.files.path(samples_file))) if keep else None
        for k, (pid, pose) in enumerate(pose_set, start=1):
            _progress(ctx, step, started, k - 1, n, pid)
            row, block = capture_pose(ctx, step, pid, pose)
            log.append(row)
            if samples is not None:
                samples.append(pid, block)
            _progress(ctx, step, started, k, n, pid)
    step.measure("poses_captured", n, "poses")


def _progress(ctx: Context, step: Step, started: float, done: int, n: int, pid: str) -> None:
    """Pose ``done`` of ``n``; time left in clock seconds (what the stand needs) and in wall
    seconds (what the operator waits), from the average time per pose so far."""
    eta_s = None if done == 0 else (ctx.clock.now() - started) / done * (n - done)
    ctx.emit(
        "progress", step=step.name, k=done, n=n, pose=pid, eta_s=eta_s,
        eta_wall_s=None if eta_s is None else eta_s / ctx.clock.scale,
    )


def capture(ctx: Context) -> None:
    """Capture the calibration pose set into captures.csv."""
    pose_set = load_pose_set(ctx.config.calibration.calibration_poses, "calibration")
    check_travel(ctx, pose_set)
    with ctx.step("capture") as step:
        capture_pose_set(ctx, step, pose_set, "captures.csv", "samples.csv")


def recapture(ctx: Context, step: Step, pose_set: PoseSet, ids: list[str], filename: str) -> None:
    """Capture the poses ``ids`` of ``pose_set`` again, into ``filename`` of this run (the
    fit named them inconsistent); their rows take the place of the first captures."""
    poses = dict(pose_set.poses)
    ensure_homed(ctx)
    started = ctx.clock.now()
    with CaptureLog(ctx.files.path(filename)) as log:
        for k, pid in enumerate(ids, start=1):
            _progress(ctx, step, started, k - 1, len(ids), pid)
            row, _ = capture_pose(ctx, step, pid, poses[pid])
            log.append(row)
            _progress(ctx, step, started, k, len(ids), pid)
