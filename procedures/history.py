"""The probe's own history: when a serial comes back (rework, a returned probe), its new
calibration against its previous one — from this station's records, else the line's
central store. A hard-iron shift beyond both fits' uncertainty (calib.history) is reported
(``history`` in run.json, and a warning); the shifts several returning probes share feed
the seat's watch (rig.records.seat_watch), since a magnetised seat shifts them all alike.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from calib import history
from calib.errors import CalibrationError
from calib.model import CoefficientsFormatError, ProbeCoefficients
from calib.refine import MAG_PARAMS
from calib.uncertainty import fit_state
from rig.errors import RigError
from rig.runner import Context


def _hard_iron(doc: dict[str, Any], total_field_ut: float | None
               ) -> tuple[tuple[np.ndarray, np.ndarray], str]:
    """A calibration's hard iron in nT (a magnetometer normalised to the field: through
    the site's ``[earth] total_field_ut``, else as a fraction of the field) and its unit."""
    c = ProbeCoefficients.from_json(json.dumps(doc))
    state = fit_state(c.accelerometer.matrix, c.accelerometer.bias, c.magnetometer.matrix,
                      c.magnetometer.bias, 0.0, 1.0, c.fit or {})
    field = c.reference.total_field_ut
    scale, unit = ((1e3, "nT") if field is not None else (total_field_ut * 1e3, "nT")
                   if total_field_ut else (1.0, "of the field"))
    return history.hard_iron(c.magnetometer.matrix, c.magnetometer.bias,
                             state.covariance[MAG_PARAMS, MAG_PARAMS], scale), unit


def previous(ctx: Context) -> dict[str, Any] | None:
    """The probe's latest calibration before this run that was written to it: here, else
    across the line (run id, station, start, coefficients.json); None for a new probe."""
    store, serial = ctx.files.store, ctx.serial
    for r in store.list(serial=serial, limit=10_000):  # newest first
        if r.run_id == ctx.run_id or r.procedure != "eol" or r.coefficients_crc is None:
            continue
        try:
            doc = json.loads((store.root / r.path / "coefficients.json").read_text("utf-8"))
        except (OSError, ValueError):
            continue
        return {"run_id": r.run_id, "station": r.station, "started_at": r.started_at,
                "document": doc}
    if not ctx.config.records.central or serial is None:
        return None
    try:
        from rig.records import central

        settings = central.Settings.of(ctx.config)
        with central.connect(settings) as conn:
            return central.previous_calibration(conn, serial, ctx.files.record["started_at"])
    except (RigError, central.psycopg.Error) as exc:
        ctx.emit("message", text=f"the line's central store could not say the probe's "
                                 f"previous calibration: {exc}")
        return None


def compare(ctx: Context) -> None:
    """After the fit: the new hard iron against the probe's previous calibration."""
    before = previous(ctx)
    if before is None:
        return
    field = ctx.config.earth.total_field_ut
    try:
        now, unit = _hard_iron(
            json.loads(ctx.files.path("coefficients.json").read_text("utf-8")), field)
        then, unit_then = _hard_iron(before["document"], field)
    except (OSError, ValueError, CoefficientsFormatError, CalibrationError):
        return  # an unreadable calibration says nothing of the probe
    if unit != unit_then:
        return  # one in µT, one normalised to an unknown field: not comparable
    found = history.shift(now, then, ctx.config.calibration.false_alarm_probability)
    ctx.files.record["history"] = {
        "previous_run": before["run_id"], "previous_station": before["station"],
        "previous_at": before["started_at"], "unit": unit, "hard_iron": now[0].tolist(),
        "previous_hard_iron": then[0].tolist(), "shift": list(found.change_nt),
        "shift_covariance": [list(r) for r in found.covariance_nt], "chi2": found.chi2,
        "chi2_limit": found.chi2_limit, "significant": found.significant,
    }
    if found.significant:
        size = (f"{found.size_nt:.0f} nT" if unit == "nT"
                else f"{100 * found.size_nt:.2g} % of the field")
        warning = (f"probe {ctx.serial} came back with its hard iron shifted by "
                   f"{size} ({found.sigmas:.0f}σ) since its calibration in run "
                   f"{before['run_id']} at {before['station']}: its own iron changed (rework, a "
                   "knock, a magnetised part), or the seat did")
        ctx.files.record.setdefault("warnings", []).append(warning)
        ctx.emit("message", text=f"warning: {warning}")
