"""The seat's watch between qualifications: the magnetometer biases of the probes
calibrated since the station's last qualification (rig.records.stats.seat_shift), and the
hard-iron shifts several returning probes share since their calibrations before
(calib.history.shared: their own bias cancels, so a smaller seat field shows), read from
the local records. The EOL warns with it before it captures, the daemon shows it on the
operator page, and it makes a check due (rig.records.checks)."""

from __future__ import annotations

from rig.config import StationConfig
from rig.errors import BadInput
from rig.records import stats
from rig.records.qualification import station_state
from rig.records.store import RecordStore


def seat_shift(config: StationConfig, store: RecordStore | None = None) -> stats.Signal | None:
    """The shift of the magnetometer biases over the EOL runs since the latest
    qualification (all of them when there is none), or None. ``store``: one that keeps
    its points in memory between calls (the daemon's)."""
    try:
        latest = station_state(config).latest
        since = None if latest is None else stats.since_text(latest.qualified_at.isoformat())
        points = (store or RecordStore(config.records_dir)).eol_points(since)
    except (BadInput, OSError):
        return None  # the records say nothing usable: nothing to warn of
    return stats.seat_signal(points) or returning_shift(
        points, config.calibration.false_alarm_probability)


RETURNING = "returning probes' hard iron"


def returning_shift(points: list[stats.RunPoint], false_alarm: float) -> stats.Signal | None:
    """The hard-iron shift the returning probes among ``points`` share (procedures.history),
    as a signal of the seat's watch, or None."""
    from calib import history

    shifts = [p for p in stats.in_order(points) if p.hard_iron_shift]
    units = {p.hard_iron_shift["unit"] for p in shifts}  # type: ignore[index]
    if len(units) != 1:
        return None  # none, or calibrations in µT and normalised ones: not one field
    found = [(p, history.Shift(tuple(p.hard_iron_shift["shift"]),  # type: ignore[index]
                               tuple(map(tuple, p.hard_iron_shift["shift_covariance"])),  # type: ignore[index]
                               0.0, 0.0)) for p in shifts]
    common = history.shared([s for _, s in found], false_alarm)
    if common is None:
        return None
    unit = units.pop()
    mean = ", ".join(f"{v:+.0f}" if unit == "nT" else f"{v:+.2g}" for v in common.mean_nt)
    words = f"shifted together by ({mean}) {unit} since their calibrations before"
    return stats.Signal.of(RETURNING, 0, words, "shift", [p.run_id for p, _ in found])


def warning(shift: stats.Signal | None) -> str | None:
    """What the operator and the next EOLs are told of a shift (None: nothing)."""
    if shift is None or shift.chart != RETURNING:
        return stats.seat_warning(shift)
    return (f"the seat may be magnetised: the hard iron of {len(shift.run_ids)} returning "
            f"probes {shift.words} (since run {shift.since_run}): check the station "
            "(rig check) or qualify it")


def seat_warning(config: StationConfig) -> str | None:
    """"the seat may be magnetised since run …: qualify the station", or None."""
    return warning(seat_shift(config))
