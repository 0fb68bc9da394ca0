"""The seat's watch between qualifications: the magnetometer biases of the probes
calibrated since the station's last qualification (rig.records.stats.seat_shift), read
from the local records. The EOL warns with it before it captures, the daemon shows it on
the operator page."""

from __future__ import annotations

from rig.config import StationConfig
from rig.errors import BadInput
from rig.records import stats
from rig.records.qualification import station_state
from rig.records.store import RecordStore


def seat_shift(config: StationConfig) -> stats.Signal | None:
    """The shift of the magnetometer biases over the EOL runs since the latest
    qualification (all of them when there is none), or None."""
    try:
        latest = station_state(config).latest
        since = None if latest is None else stats.since_text(latest.qualified_at.isoformat())
        points = RecordStore(config.records_dir).eol_points(since)
    except (BadInput, OSError):
        return None  # the records say nothing usable: nothing to warn of
    return next((s for s in stats.compute(points).signals if s.rule == 0), None)


def seat_warning(config: StationConfig) -> str | None:
    """"the seat may be magnetised since run …: qualify the station", or None."""
    return stats.seat_warning(seat_shift(config))
