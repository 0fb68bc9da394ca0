"""Run records that look like a station's, made fast: for the sync tests and the sync
benchmark (a backlog of a thousand runs in seconds, without running a thousand EOLs).

Each run is an EOL as the runner files it — identify, capture, fit, verify, write with
their measurements and limits, the validation poses in the verify step's data, a
``coefficients.json`` and the summary — written through the station's own ``RunFiles``,
so the index and the outbox see them as they see real runs.
"""

from __future__ import annotations

import json
from datetime import UTC, datetime, timedelta

import numpy as np

from calib.quantities import AZ, INC, QUANTITIES, TF
from rig.files import utc_now
from rig.records.store import RecordStore

_STEPS = ("identify", "capture", "fit", "verify", "write")


def make_runs(
    store: RecordStore,
    n: int,
    *,
    station: str = "EOL-1",
    serials: int = 50,
    seed: int = 0,
    start: datetime | None = None,
) -> list[str]:
    """``n`` passed EOL runs of ``serials`` probes at ``station``; their run ids."""
    rng = np.random.default_rng(seed)
    t0 = start or datetime(2026, 12, 1, 6, 0, tzinfo=UTC)
    ids = []
    for i in range(n):
        when = t0 + timedelta(minutes=4 * i, seconds=int(rng.integers(0, 60)))
        serial = f"PR-{100 + int(rng.integers(0, serials)):06d}"
        record = eol_record(rng, when, serial, station)
        files = store.new_run(record)
        files.bind_serial(serial)
        files.write("coefficients.json", json.dumps(coefficients_doc(rng, serial), indent=2))
        files.save()
        ids.append(record["run_id"])
    return ids


def eol_record(
    rng: np.random.Generator, when: datetime, serial: str, station: str
) -> dict[str, object]:
    run_id = f"{when:%Y%m%d-%H%M%S}-{int(rng.integers(0, 2**24)):06x}"
    inc, tf, az = (float(abs(rng.normal(0, s))) for s in (0.01, 0.01, 0.03))
    durations = (0.2, 97.0 + rng.normal(0, 2), 0.5, 75.0 + rng.normal(0, 2), 0.24)
    steps, t = [], when
    for name, duration in zip(_STEPS, durations, strict=True):
        end = t + timedelta(seconds=float(duration))
        steps.append({
            "name": name, "status": "pass", "started_at": _iso(t), "ended_at": _iso(end),
            "duration_s": round(float(duration), 3),
            "measurements": _measurements(name, inc, tf, az), "data": _data(rng, name),
            "error": None,
        })  # fmt: skip
        t = end
    return {
        "format": "rig-run/1",
        "run_id": run_id,
        "procedure": "eol",
        "parent_run": None,
        "options": {"procedure": "eol", "expected_serial": serial},
        "status": "pass",
        "started_at": _iso(when),
        "ended_at": _iso(t),
        "station": {"name": station, "config": "station.toml"},
        "operator": "line-operator",
        "host": f"{station.lower()}-pc",
        "versions": {"rig": "0.1.0", "python": "3.11.7"},
        "probe": {"serial": serial, "firmware": "2.4.1", "device_name": "INC-3AM"},
        "steps": steps,
        "summary": {
            "coefficients_written": True, "coefficients_crc": int(rng.integers(0, 2**32)),
            INC.max_key: inc, TF.max_key: tf, AZ.max_key: az,
            "verification": "pass", "cycle_time_s": round(sum(durations), 3),
        },
        "timing_s": {"moves": 120.0, "settling": 30.0, "sampling": 20.0},
        "error": None,
    }


def _measurements(step: str, inc: float, tf: float, az: float) -> list[dict[str, object]]:
    def m(name: str, value: float, unit: str, high: float | None = None, low: float | None = None):
        outcome = "info" if high is None and low is None else "pass"
        return {"name": name, "value": value, "unit": unit, "low": low, "high": high,
                "outcome": outcome}  # fmt: skip

    if step == "capture":
        return [m("poses_captured", 24, "")]
    if step == "fit":
        return [m(f"fit_{INC.rms_key}", inc / 3, "deg"), m(f"fit_{AZ.rms_key}", az / 3, "deg"),
                m("dip_deg", 58.0, "deg"), m("condition_number", 2.1, "")]  # fmt: skip
    if step == "verify":
        # (its largest error, its limit) per quantity, in the table's order
        errors = ((inc, 0.1), (tf, 0.5), (az, 1.5), (1e-4, 0.005), (2e-4, 0.01), (0.02, 0.5))
        return [m("poses_captured", 16, ""),
                *(m(q.max_key, value, q.unit, limit)
                  for q, (value, limit) in zip(QUANTITIES, errors, strict=True))]
    if step == "write":
        return [m("check_gravity_g", 0.9995, "g", 1.01, 0.99)]
    return []


def _data(rng: np.random.Generator, step: str) -> dict[str, object]:
    if step != "verify":
        return {}
    poses = [
        {"pose": f"V{k:02d}", "azimuth_deg": 22.5 * k, "inclination_deg": -60.0 + 8 * k,
         "toolface_deg": 45.0 * (k % 8), INC.record_key: float(rng.normal(0, 0.004)),
         TF.record_key: float(rng.normal(0, 0.004)), AZ.record_key: float(rng.normal(0, 0.01)),
         "pass": True}
        for k in range(1, 17)
    ]  # fmt: skip
    return {"pose_set": "validation", "poses": poses, "verdict": "pass"}


def coefficients_doc(rng: np.random.Generator, serial: str) -> dict[str, object]:
    def sensor(scale: float, unit: str) -> dict[str, object]:
        matrix = (np.eye(3) + rng.normal(0, 0.01, (3, 3))) * scale
        return {"matrix": matrix.tolist(), "bias": rng.normal(0, 50, 3).tolist(), "unit": unit}

    return {
        "format": "rig-coefficients/1",
        "probe": {"serial": serial},
        "accelerometer": sensor(1 / 16384, "g"),
        "magnetometer": sensor(0.1, "uT"),
        "reference": {"dip_deg": 58.0, "total_field_ut": 52.0},
        "method": "two-stage",
        "fit": {"made": utc_now()},
    }


def _iso(t: datetime) -> str:
    return t.isoformat(timespec="milliseconds").replace("+00:00", "Z")
