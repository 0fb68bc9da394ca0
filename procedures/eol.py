"""The end-of-line calibration of one probe: identify → capture → fit → verify → write.

Both pose sets are checked against the stand's travel before anything moves. Nothing is
written unless verification passed; a probe that fails is left with the calibration it
came with.
"""

from __future__ import annotations

from procedures.capture import capture, check_travel
from procedures.fit import fit
from procedures.identify import identify
from procedures.posesets import load_pose_set
from procedures.verify import verify
from procedures.write import write
from rig.runner import Context


def eol(ctx: Context) -> None:
    poses = ctx.config.calibration
    check_travel(
        ctx,
        load_pose_set(poses.calibration_poses, "calibration"),
        load_pose_set(poses.validation_poses, "validation"),
    )
    ctx.files.record["summary"].update(coefficients_written=False, coefficients_crc=None)
    identify(ctx)
    capture(ctx)
    fit(ctx)
    if ctx.failed:
        return
    verify(ctx)
    if not ctx.results.get("verified"):
        ctx.emit("message", text="verification failed: nothing was written to the probe")
        return
    write(ctx)
