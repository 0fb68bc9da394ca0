"""The end-of-line calibration of one probe: identify → capture (calibration and
validation poses in one tour) → fit → verify (the validation captures against the new
coefficients) → write.

First the station's qualification is consulted (procedures.qualify.station_correction):
refused when a required one is stale, failed or missing, before anything is touched; a
passing one's seat tilt is corrected in the fit, so the coefficients are against the
probe's housing. A station that checks itself ([checks]) refuses an EOL while a check is
due or its last check failed (procedures.check.check_due), and a calibration written
clears that probe's earlier ones under review. The seat's watch (rig.records.seat_watch)
warns, in the record and to the operator, when the magnetometer biases of the probes
calibrated since have shifted together.

Both pose sets are checked against the stand's travel before anything moves. Nothing is
written unless verification passed; a probe that fails is left with the calibration it
came with.
"""

from __future__ import annotations

from procedures.capture import capture_all, pose_sets
from procedures.check import check_due, recalibrated
from procedures.fit import fit
from procedures.history import compare
from procedures.identify import identify
from procedures.qualify import reference_equipment, station_correction
from procedures.tour import CALIBRATION, VALIDATION
from procedures.verify import verify
from procedures.write import write
from rig.records.seat_watch import seat_shift, warning
from rig.runner import Context


def eol(ctx: Context) -> None:
    reference_equipment(ctx)  # a due date that has passed: warned, or refused
    station_correction(ctx)  # a station whose qualification does not allow it: refused
    shift = seat_shift(ctx.config)  # the probes calibrated here since it: the seat's watch
    check_due(ctx, shift)  # a station due a check, or whose last check failed: refused
    seat = warning(shift)
    if seat:
        ctx.files.record.setdefault("warnings", []).append(seat)
        ctx.emit("message", text=f"warning: {seat}")
    pose_sets(ctx, CALIBRATION, VALIDATION)  # refused before anything moves
    ctx.files.record["summary"].update(coefficients_written=False, coefficients_crc=None)
    identify(ctx)
    capture_all(ctx)
    fit(ctx)
    if ctx.failed:
        return
    compare(ctx)  # a probe that comes back: its hard iron against its calibration before
    verify(ctx)
    if not ctx.results.get("verified"):
        ctx.emit("message", text="verification failed: nothing was written to the probe")
        return
    write(ctx)
    if ctx.files.record["summary"].get("coefficients_written"):
        recalibrated(ctx)  # its calibrations under review are superseded
