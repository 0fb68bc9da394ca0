"""The station configuration (``station.toml``), validated on load.

Each section is a frozen dataclass; the loader checks every key against the dataclass
fields (unknown keys, types, choices and ranges) and every error names the file, the key
path and what was expected. ``StationConfig()`` with no file is the built-in default: the
simulated bench, so ``rig … --sim`` needs no file at all.

To add a setting, add a field with a default (and ``metadata={"min": …, "max": …}`` for a
range) to its section: the loader, the defaults and the error messages follow.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import hashlib
import math
import os
import re
import tomllib
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from rig.devices import SERIAL_PATTERN
from rig.errors import ConfigError

DEFAULT_FILE = "<built-in simulated bench>"
MAX_FILE_BYTES = 1024 * 1024  # a station config is a few kilobytes


def default_records_dir() -> Path:
    """Where runs are recorded when the station config does not say (``records_dir``): a
    per-user data directory that does not depend on where the command is run —
    ``$XDG_DATA_HOME/rig/runs``, else ``~/.local/share/rig/runs``."""
    base = os.environ.get("XDG_DATA_HOME", "")
    root = Path(base) if os.path.isabs(base) else Path.home() / ".local" / "share"
    return root / "rig" / "runs"


def _range(lo: float | None = None, hi: float | None = None) -> dict[str, float | None]:
    return {"min": lo, "max": hi}


def _check_stand_map(value: Any, path: str, where: str) -> None:
    from rig.stand.map import parse_map  # the map's own parser names the exact key path

    parse_map(value, where, path)


def _driver_name(value: str, path: str, where: str) -> None:
    if not re.fullmatch(r"[a-z][a-z0-9_-]{0,31}", value):
        raise ConfigError(
            where, path, f"expected a driver name (lower-case letters, digits, - and _), "
            f"got {value!r}"
        )


# A section with a ``driver`` key and a ``settings`` field: the driver's own table
# ([probe.NAME], [stand.NAME]) is validated by the driver's schema (rig.drivers).
_DRIVER_TABLE = {"internal": True, "driver_table": True}


@dataclass(frozen=True)
class StandConfig:
    """How to reach the calibration stand: the driver (``rig.stands``), by default the
    built-in Modbus one, whose settings are the keys below."""

    driver: str = field(default="modbus", metadata={"check": _driver_name})
    transport: Literal["tcp", "rtu", "rtu-over-tcp"] = "tcp"
    host: str = "127.0.0.1"
    port: int = field(default=502, metadata=_range(0, 65535))
    serial_port: str = ""  # rtu: e.g. /dev/ttyUSB0
    baudrate: int = field(default=115200, metadata=_range(1200, 4_000_000))
    parity: Literal["N", "E", "O"] = "E"
    stopbits: int = field(default=1, metadata=_range(1, 2))
    device_id: int = field(default=1, metadata=_range(0, 247))
    timeout_s: float = field(default=1.0, metadata=_range(0.01, 60))  # per request, wall time
    retries: int = field(default=3, metadata=_range(0, 20))  # for transient faults only
    retry_backoff_s: float = field(default=0.05, metadata=_range(0, 10))
    # more failed requests than this fraction of the last 50 ends the run: a limping stand
    max_error_rate: float = field(default=0.2, metadata=_range(0, 1))
    poll_interval_s: float = field(default=0.05, metadata=_range(0.001, 5))  # clock time
    # a move may take its trapezoid time + 10 % + INPOS_TIME + this (clock time)
    settle_timeout_s: float = field(default=3.0, metadata=_range(0, 600))
    # The register map: "RS-3" (built in) or a table describing another stand.
    map: str | dict[str, Any] = field(default="RS-3", metadata={"check": _check_stand_map})
    # a plugin driver's [stand.NAME], validated by its schema (None: it has none)
    settings: Any = field(default=None, metadata=_DRIVER_TABLE)


@dataclass(frozen=True)
class SleeveConfig:
    """How to reach the thermal sleeve TS-150 (thermal-sleeve-modbus.md): on the stand's
    RS-485 bus as device 2, or Modbus TCP. ``present = false``: the station has none."""

    present: bool = False
    transport: Literal["tcp", "rtu", "rtu-over-tcp"] = "tcp"
    host: str = "127.0.0.1"
    port: int = field(default=502, metadata=_range(0, 65535))
    serial_port: str = ""  # rtu: the stand's RS-485 port, e.g. /dev/ttyUSB0
    baudrate: int = field(default=115200, metadata=_range(1200, 4_000_000))
    parity: Literal["N", "E", "O"] = "E"
    stopbits: int = field(default=1, metadata=_range(1, 2))
    device_id: int = field(default=2, metadata=_range(0, 247))
    timeout_s: float = field(default=1.0, metadata=_range(0.01, 60))  # per request, wall time
    retries: int = field(default=3, metadata=_range(0, 20))  # no answer, busy
    retry_backoff_s: float = field(default=0.05, metadata=_range(0, 10))
    # the station talks to the sleeve at least this often while it runs (clock time): well
    # inside the sleeve's own 30 s watchdog, which holds it off when the station is silent
    keepalive_s: float = field(default=10.0, metadata=_range(0.1, 25))


@dataclass(frozen=True)
class CanConfig:
    interface: str = "socketcan"  # any python-can interface: socketcan, pcan, kvaser, virtual…
    channel: str = "can0"
    bitrate: int = field(default=250_000, metadata=_range(10_000, 1_000_000))
    node_id: int = field(default=0x21, metadata=_range(1, 127))
    sdo_timeout_s: float = field(default=1.0, metadata=_range(0.01, 30))
    heartbeat_timeout_s: float = field(default=2.0, metadata=_range(0.1, 60))
    retries: int = field(default=3, metadata=_range(0, 20))  # SDO timeouts and a busy probe


@dataclass(frozen=True)
class SerialConfig:
    port: str = ""  # e.g. /dev/ttyUSB1
    baudrate: int = field(default=115200, metadata=_range(1200, 4_000_000))
    timeout_s: float = field(default=0.5, metadata=_range(0.01, 30))
    retries: int = field(default=3, metadata=_range(0, 20))


@dataclass(frozen=True)
class ProbeConfig:
    """The probe: its driver (``rig.probes``), by default the built-in INC-3AM, whose
    settings are ``interface`` (CANopen on CAN, or the framed serial protocol), ``can`` and
    ``serial``; a plugin driver's settings are its own table, ``[probe.NAME]``."""

    driver: str = field(default="inc3am", metadata={"check": _driver_name})
    interface: Literal["can", "serial"] = "can"
    sample_rate_hz: int = field(default=100, metadata=_range(10, 200))
    can: CanConfig = field(default_factory=CanConfig)
    serial: SerialConfig = field(default_factory=SerialConfig)
    settings: Any = field(default=None, metadata=_DRIVER_TABLE)


def _window_samples(value: int, path: str, where: str) -> None:
    if value < 4:
        raise ConfigError(
            where, path, f"{value} samples can never pass: stillness is judged from the two "
            "halves of the window, so it takes at least 4 (2 per half)"
        )


_SAMPLES = {**_range(1, 100_000), "check": _window_samples}


@dataclass(frozen=True)
class CaptureConfig:
    """How each pose is captured."""

    samples_per_pose: int = field(default=50, metadata=_SAMPLES)  # a calibration pose
    validation_samples_per_pose: int = field(default=20, metadata=_SAMPLES)
    settle_window_samples: int = field(default=20, metadata=_range(3, 10_000))
    settle_max_s: float = field(default=5.0, metadata=_range(0, 600))
    retries_per_pose: int = field(default=1, metadata=_range(0, 10))
    # a window may miss this fraction of its samples (a missing sample biases nothing)
    max_drop_fraction: float = field(default=0.05, metadata=_range(0, 0.5))
    # stand time a whole run may take before it ends as an error (0: no limit)
    run_budget_s: float = field(default=900.0, metadata=_range(0, 86_400))
    keep_samples: bool = False  # also keep every raw sample (samples.csv beside the captures)
    # before a pose, when the probe's temperature (over the poses just captured) moves faster
    # than this, wait until it does not, for at most thermal_wait_max_s per run (0: never)
    max_temperature_rate_c_per_min: float = field(default=0.2, metadata=_range(0, 100))
    thermal_wait_max_s: float = field(default=120.0, metadata=_range(0, 86_400))


@dataclass(frozen=True)
class LimitsConfig:
    """Verification limits (± degrees) and the azimuth-check bound (calib.qc.Limits)."""

    inclination_deg: float = field(default=0.1, metadata=_range(0, 90))
    azimuth_deg: float = field(default=1.5, metadata=_range(0, 180))
    toolface_deg: float = field(default=0.5, metadata=_range(0, 180))
    azimuth_max_inclination_deg: float = field(default=80.0, metadata=_range(0, 90))
    toolface_max_inclination_deg: float = field(default=80.0, metadata=_range(0, 90))
    gravity_g: float = field(default=0.005, metadata=_range(0, 1))  # | |G| − 1 g |
    field_fraction: float = field(default=0.01, metadata=_range(0, 1))  # | |B| − F | / F
    dip_deg: float = field(default=0.5, metadata=_range(0, 90))  # against the reference dip
    # "simple": |error| ≤ limit; "guarded": |error| + U ≤ limit (U expanded, k = 2)
    decision: Literal["simple", "guarded"] = "simple"
    # the fit step's limits on the stand's zero offsets the fit estimates
    stand_azimuth_zero_deg: float = field(default=1.0, metadata=_range(0, 180))
    stand_inclination_zero_deg: float = field(default=0.25, metadata=_range(0, 90))


@dataclass(frozen=True)
class FieldConfig:
    """The local Earth field at the station. The dip is always estimated by the fit; a
    dip or total field given here is a check of the fit, with these tolerances."""

    dip_deg: float | None = field(default=None, metadata=_range(-90, 90))
    total_field_ut: float | None = field(default=None, metadata=_range(1, 200))
    dip_tolerance_deg: float = field(default=0.25, metadata=_range(0, 90))
    # the total field the probe shows through its nominal sensitivity (0x2100) against
    # total_field_ut, as a fraction: the probe type's sensitivity spread
    total_field_tolerance_fraction: float = field(default=0.10, metadata=_range(0, 1))


@dataclass(frozen=True)
class CalibrationConfig:
    method: Literal["two-stage", "paper"] = "two-stage"
    # a pose set name in procedures/posesets, or a path; of a file whose poses have roles,
    # the poses of that role
    calibration_poses: str = "default"
    validation_poses: str = "default"
    # each consistency test of the fit (a pose, a change point, the χ² of the whole fit)
    # fires on clean captures with this probability
    false_alarm_probability: float = field(default=1e-4, metadata=_range(1e-12, 0.1))
    # 1σ of each stand axis' true angle about its read-back, per move (the noise model)
    stand_repeatability_deg: float = field(default=0.003, metadata=_range(0, 1))
    # times the EOL recaptures the poses the fit names inconsistent and fits again
    recaptures: int = field(default=2, metadata=_range(0, 10))
    # the probe model's per-sample noise (1σ per axis; 0: unknown): an axis noisier than
    # calib.noise.NOISY_RATIO times this is refused, as one that noisy against its sensor's
    # other axes always is
    expected_acc_noise_mg: float = field(default=0.0, metadata=_range(0, 1000))
    expected_mag_noise_ut: float = field(default=0.0, metadata=_range(0, 100))


def _check_locale(value: str, path: str, where: str) -> None:
    if value and not re.fullmatch(r"[A-Za-z]{2,3}(-[A-Za-z0-9]{2,8})*", value):
        raise ConfigError(where, path, f"expected a language tag (en-GB, de-DE), got {value!r}")


def _check_hosts(value: tuple[str, ...], path: str, where: str) -> None:
    from rig.daemon.guard import normal_host

    for i, host in enumerate(value):
        if normal_host(host) is None:
            raise ConfigError(
                where, f"{path}[{i}]", f"expected a host name or an IP address, got {host!r}"
            )


@dataclass(frozen=True)
class DaemonConfig:
    """`rig serve` (``[daemon]``)."""

    host: str = "127.0.0.1"
    port: int = field(default=8080, metadata=_range(0, 65535))
    # bearer token for requests that change anything
    token: str | None = field(default=None, metadata={"secret": lambda value: "********"})
    # the names and addresses clients reach the daemon by, besides loopback and `host`
    # (a Host header naming anything else is refused: DNS rebinding)
    allowed_hosts: tuple[str, ...] = field(default=(), metadata={"check": _check_hosts})
    auto_start: bool = False  # a probe newly seen in the fixture starts the EOL
    probe_poll_s: float = field(default=1.0, metadata=_range(0.05, 60))  # fixture look, idle
    sse_keepalive_s: float = field(default=15.0, metadata=_range(0.1, 300))  # event stream
    # event-stream clients at once (over it: 503); each holds a socket for its life
    max_event_clients: int = field(default=64, metadata=_range(1, 10_000))
    # file descriptors kept free for the runs' records: a request that would eat into
    # them is refused (503), so no number of clients can make a record unsavable
    reserved_fds: int = field(default=128, metadata=_range(16, 100_000))
    # reading (status, runs, reports, events, the page) from another machine without the
    # token; off: only loopback reads without it
    public_reads: bool = False
    # how the operator page writes times (BCP 47, e.g. "de-DE"; empty: the browser's), 24 h
    locale: str = field(default="", metadata={"check": _check_locale})
    # the sound the operator page plays when a run ends: "verdict" (a rising chime for a
    # pass, a low double tone for a fail, a long low tone for an error or abort), "beep"
    # (one tone whatever the outcome), "off"
    end_sound: Literal["verdict", "beep", "off"] = "verdict"


@dataclass(frozen=True)
class OperatorConfig:
    """What the station asks of the person at it (``[operator]``)."""

    confirm_seated: bool = False  # ask "seat the probe and confirm" before the stand moves
    scan_unreadable_serial: bool = True  # a probe whose serial cannot be read: scan the label
    prompt_timeout_s: float = field(default=600.0, metadata=_range(0, 86400))  # 0: no limit
    # a run starts only with the operator named (the page's badge or name, the API's
    # requested_by); without it the page and the API name "operator page" / the client
    require_identity: bool = False


@dataclass(frozen=True)
class StationInfoConfig:
    """The station's reference equipment, as its calibration certificates name it
    (``[station]``): the stand's asset number and calibration due date, the master
    probe's (``[qualification] master_serial`` and ``certificate``) due date. A date that
    has passed is a warning on the certificate, or with ``on_overdue = "refuse"`` the EOL
    is refused before anything moves."""

    stand_asset: str = ""  # the stand's asset or inventory number
    stand_calibration_due: datetime.date | None = None  # YYYY-MM-DD (a TOML date)
    master_calibration_due: datetime.date | None = None
    on_overdue: Literal["warn", "refuse"] = "warn"


@dataclass(frozen=True)
class QualityConfig:
    """What the quality department signs (``[quality]``)."""

    # a passed EOL's certificate is "awaiting release" until a second, named person
    # releases it (`rig runs release`, the operator page)
    require_release: bool = False
    # certificate.pdf beside report.html: "auto" with Chromium when one is found,
    # "off", or the path of a Chromium-compatible browser
    pdf: str = "off"


def _central_url(value: str, path: str, where: str) -> None:
    from rig.records.url import check_url_shape  # libpq checks it whole where it is used

    check_url_shape(value, path, where)


def _mask_url(value: str) -> str:
    from rig.records.url import mask_url

    return mask_url(value)


@dataclass(frozen=True)
class RecordsConfig:
    """The central store the station forwards its records to (``[records]``). The records
    on the station's disk stay the source of truth; PostgreSQL gets a copy when it can."""

    # postgresql://user:password@host:5432/db?sslmode=verify-full&sslrootcert=… (any libpq
    # URL or "key=value" string); RIG_DATABASE_URL, when set, takes its place
    central: str | None = field(
        default=None, metadata={"check": _central_url, "secret": _mask_url}
    )
    connect_timeout_s: int = field(default=5, metadata=_range(2, 120))  # libpq: whole seconds
    statement_timeout_s: float = field(default=15.0, metadata=_range(0.1, 3600))  # per statement
    sync_interval_s: float = field(default=30.0, metadata=_range(1, 86400))  # rig serve, retry
    sync_budget_s: float = field(default=300.0, metadata=_range(1, 86400))  # one sync at most
    batch_runs: int = field(default=50, metadata=_range(1, 1000))  # runs per transaction
    # a run starts only with this much room for its records (a run takes ~0.2 MB, 7 inodes)
    min_free_mb: float = field(default=50.0, metadata=_range(0, 1_000_000))
    min_free_inodes: int = field(default=200, metadata=_range(0, 10**9))
    # where ``central`` came from, for the errors libpq finds in it
    central_from: str = field(default="", metadata={"internal": True})


DATABASE_URL_ENV = "RIG_DATABASE_URL"


def _probe_serial(value: str, path: str, where: str) -> None:
    if not SERIAL_PATTERN.fullmatch(value):
        raise ConfigError(where, path, f"expected a probe serial number PR-nnnnnn, got {value!r}")


@dataclass(frozen=True)
class QualificationConfig:
    """Station qualification with a master probe (``[qualification]``, `rig qualify`).

    With ``master_serial`` set the station requires it: an EOL runs only on a passing
    qualification younger than ``max_age_h`` (else refused, or with ``on_stale = "warn"``
    run with a warning). Without it an EOL applies a valid qualification when there is one
    and runs as before when there is none."""

    master_serial: str | None = field(default=None, metadata={"check": _probe_serial})
    # the master probe's certificate: its coefficients against its housing (a
    # rig-coefficients/1 file; relative: to the station config); --sim makes one
    certificate: Path | None = None
    max_age_h: float = field(default=24.0, metadata=_range(0.01, 8760))
    on_stale: Literal["refuse", "warn"] = "refuse"  # stale, failed or no qualification
    poses: str = "default"  # the pose set captured in each orientation (all its poses)
    revisits: int = field(default=6, metadata=_range(0, 100))  # poses visited again, per half
    # samples averaged per pose: the stand's repeatability (3 mdeg) is measured against
    # the noise of the averages (0.5 mg per sample: 2 mdeg of INC at 200)
    samples_per_pose: int = field(default=200, metadata=_range(4, 100_000))
    # limits of a passing qualification
    max_tilt_deg: float = field(default=1.0, metadata=_range(0, 10))  # the seat's tilt
    max_tilt_se_deg: float = field(default=0.01, metadata=_range(0, 10))  # its standard error
    turn_tolerance_deg: float = field(default=10.0, metadata=_range(0, 90))  # 180° ± this
    max_repeatability_mdeg: float = field(default=10.0, metadata=_range(0, 1000))  # per axis
    # the master probe against its certificate: the largest error anywhere
    drift_inclination_deg: float = field(default=0.02, metadata=_range(0, 90))
    drift_toolface_deg: float = field(default=0.1, metadata=_range(0, 180))
    drift_azimuth_deg: float = field(default=0.1, metadata=_range(0, 180))
    # the field a magnetised seat adds, in the probe's frame (hard iron, |vector|): every
    # probe calibrated in the seat takes it for its own bias (0.1 µT: ~0.3° of AZ)
    max_seat_field_nt: float = field(default=50.0, metadata=_range(0, 1e5))
    # gauge study (rig qualify --repeat N): repeatability of a measurement over its tolerance
    grr_limit_percent: float = field(default=30.0, metadata=_range(0, 100))  # AIAG: > 30 % refused


@dataclass(frozen=True)
class ProbeFaults:
    """Faults the simulated probe injects (``[sim.probe.faults]``); all off by default."""

    drop_rate: float = field(default=0.0, metadata=_range(0, 1))  # streamed frames lost
    corrupt_rate: float = field(default=0.0, metadata=_range(0, 1))  # serial frames garbled
    reboot_after_samples: int | None = field(default=None, metadata=_range(1, 10**9))  # once
    torn_write_bytes: int | None = field(default=None, metadata=_range(0, 119))  # power loss
    power_off_s: float = field(default=2.0, metadata=_range(0, 3600))  # after it; 0: stays off
    busy_requests: int = field(default=0, metadata=_range(0, 10**6))  # refused "busy" first
    serial_number: int | None = field(default=None, metadata=_range(0, 0xFFFF_FFFF))  # 0x1018:04
    # 0x2001's gravity x reads this much off: the sanity check after a write fails
    calibrated_offset_g: float = field(default=0.0, metadata=_range(-10, 10))


_CHANNEL = Literal["", "acc_x", "acc_y", "acc_z", "mag_x", "mag_y", "mag_z"]


@dataclass(frozen=True)
class SimProbeConfig:
    """The simulated INC-3AM (``[sim.probe]``); its errors are drawn from its serial."""

    serial: str = field(default="PR-000123", metadata={"check": _probe_serial})
    firmware: str = "2.5.0"  # 2.5: takes layout-2 (temperature) blocks; "2.4.1" does not
    acc_noise_mg: float = field(default=0.5, metadata=_range(0, 1000))  # per sample, 1 σ
    mag_noise_ut: float = field(default=0.05, metadata=_range(0, 100))
    ambient_c: float = field(default=25.0, metadata=_range(-40, 125))
    warmup_c: float = field(default=0.0, metadata=_range(-50, 100))  # rise after power-up
    warmup_tau_s: float = field(default=600.0, metadata=_range(1, 1e6))
    # the sensors against their temperature T, about ambient_c (at ambient they are the
    # serial's drawn truth): each axis' bias, scale and the triad's misalignment move by up
    # to these per °C, plus quadratic and cubic terms of up to drift_curvature of that over
    # 80 °C (smooth: a cubic, as the datasheet says), drawn from the serial
    acc_drift_mg_per_c: float = field(default=0.05, metadata=_range(0, 100))  # bias, per axis
    mag_drift_ut_per_c: float = field(default=0.005, metadata=_range(0, 100))
    acc_scale_ppm_per_c: float = field(default=100.0, metadata=_range(0, 10_000))
    mag_scale_ppm_per_c: float = field(default=200.0, metadata=_range(0, 10_000))
    misalignment_mdeg_per_c: float = field(default=1.0, metadata=_range(0, 1000))
    drift_curvature: float = field(default=0.3, metadata=_range(0, 1))
    # the probe's own temperature follows the air around it (room: ambient_c; a simulated
    # sleeve's air) with this time constant; warmup_c is its self-heating on top
    thermal_tau_s: float = field(default=420.0, metadata=_range(1, 1e5))
    # vibration: time-correlated noise on the accelerometer (1σ per axis, g-frame mg),
    # an Ornstein–Uhlenbeck process of this correlation time (0: off)
    vibration_mg: float = field(default=0.0, metadata=_range(0, 1000))
    vibration_correlation_s: float = field(default=0.05, metadata=_range(1e-4, 1e4))
    # an axis that reads stuck_counts whatever it sees, or one noisy_factor times as noisy
    # ("acc_x" … "mag_z"; "": none)
    stuck_axis: _CHANNEL = ""
    stuck_counts: int = field(default=0, metadata=_range(-32768, 32767))
    noisy_axis: _CHANNEL = ""
    noisy_factor: float = field(default=10.0, metadata=_range(1, 1e4))
    state_dir: Path | None = None  # EEPROM images, a file per serial; <records_dir>/.sim-probe
    # clock time a request takes, wire and probe (charged on the in-process virtual clock)
    reply_latency_s: float = field(default=0.001, metadata=_range(0, 1))
    faults: ProbeFaults = field(default_factory=ProbeFaults)


_AXIS = Literal["", "azimuth", "inclination", "toolface"]


@dataclass(frozen=True)
class StandFaults:
    """Faults the simulated stand injects (``[sim.stand.faults]``); all off by default.

    Request faults count every request from the start (or from when faults are set);
    move faults count moves (a GLOBAL_COMMAND start or an axis COMMAND move)."""

    no_reply_every: int = field(default=0, metadata=_range(0, 10**6))  # 1: never answers
    exception_every: int = field(default=0, metadata=_range(0, 10**6))  # not executed, instead:
    exception_code: Literal[1, 2, 3, 4, 5, 6, 7, 8, 10, 11] = 6
    stall_axis: _AXIS = ""  # jams whenever it reaches stall_at_deg: alarm 2 (stall)
    stall_at_deg: float = field(default=0.0, metadata=_range(-1e6, 1e6))
    alarm_axis: _AXIS = ""  # an alarm on this axis during move number alarm_on_move
    alarm_code: int = field(default=3, metadata=_range(1, 3))  # over-travel, stall, drive fault
    alarm_on_move: int = field(default=1, metadata=_range(1, 10**6))
    estop_on_move: int = field(default=0, metadata=_range(0, 10**6))  # 0: never
    at_fraction: float = field(default=0.5, metadata=_range(0, 1))  # of that move's duration
    # during move number readback_error_on_move (until the next), this axis' encoder reads
    # readback_error_deg more than the axis truly is: ACTUAL is the target, the probe is
    # not there (0: never)
    readback_error_on_move: int = field(default=0, metadata=_range(0, 10**6))
    readback_error_axis: _AXIS = "inclination"
    readback_error_deg: float = field(default=0.0, metadata=_range(-180, 180))
    # at the start of move number slip_on_move the probe turns in its seat by this rotation
    # vector (probe frame, degrees) and stays turned (0: never)
    slip_on_move: int = field(default=0, metadata=_range(0, 10**6))
    slip_x_deg: float = field(default=0.0, metadata=_range(-10, 10))
    slip_y_deg: float = field(default=0.0, metadata=_range(-10, 10))
    slip_z_deg: float = field(default=0.0, metadata=_range(-10, 10))
    # during these moves (from each one's start to the next move) an extra magnetic field
    # (world frame: north, east, down, µT) is at the stand: steel or a current near it
    disturbance_on_moves: tuple[int, ...] = field(default=(), metadata=_range(1, 10**6))
    disturbance_north_ut: float = field(default=0.0, metadata=_range(-100, 100))
    disturbance_east_ut: float = field(default=0.0, metadata=_range(-100, 100))
    disturbance_down_ut: float = field(default=0.0, metadata=_range(-100, 100))


def _components(n: int) -> Any:
    """A check that an array has exactly ``n`` components (a vector of the simulator)."""

    def check(value: tuple, path: str, where: str) -> None:
        if len(value) != n:
            raise ConfigError(where, path, f"expected {n} components, got {len(value)}")

    return check


@dataclass(frozen=True)
class SimEncoderScale:
    """Each encoder's scale error, ppm (``[sim.stand.geometry.encoder_scale_ppm]``): the
    axis truly turns the read-back angle × (1 + ppm·10⁻⁶) (continuous axes as read, 0 …
    360°)."""

    azimuth: float = field(default=0.0, metadata=_range(-1e5, 1e5))
    inclination: float = field(default=0.0, metadata=_range(-1e5, 1e5))
    toolface: float = field(default=0.0, metadata=_range(-1e5, 1e5))


@dataclass(frozen=True)
class SimStandGeometry:
    """The simulated stand's geometry (``[sim.stand.geometry]``, calib.stand): the small
    rotation between the azimuth and the inclination axis (about x: the inclination axis
    off perpendicular to the azimuth axis; about z: an azimuth zero), the one between the
    inclination and the toolface axis (about y: an inclination zero; about z: the toolface
    axis off perpendicular to the inclination axis), degrees, and the encoders' scale."""

    inclination_axis_tilt_deg: tuple[float, ...] = field(
        default=(0.0, 0.0), metadata={"check": _components(2), **_range(-5, 5)}
    )
    toolface_axis_tilt_deg: tuple[float, ...] = field(
        default=(0.0, 0.0), metadata={"check": _components(2), **_range(-5, 5)}
    )
    encoder_scale_ppm: SimEncoderScale = field(default_factory=SimEncoderScale)


@dataclass(frozen=True)
class SimStandConfig:
    """The simulated RS-3 (``[sim.stand]``): its mechanics, as a real stand is imperfect."""

    repeatability_mdeg: float = field(default=3.0, metadata=_range(0, 1000))  # 1 σ per move
    ringing_mdeg: float = field(default=5.0, metadata=_range(0, 1000))  # after each stop
    ringing_hz: float = field(default=6.0, metadata=_range(0.1, 100))
    ringing_decay_s: float = field(default=0.2, metadata=_range(0.001, 10))  # 1/e; gone in ~5×
    # the probe sits rotated in its mount by this rotation vector (probe frame), degrees
    mount_tilt_x_deg: float = field(default=0.0, metadata=_range(-10, 10))
    mount_tilt_y_deg: float = field(default=0.0, metadata=_range(-10, 10))
    mount_tilt_z_deg: float = field(default=0.0, metadata=_range(-10, 10))
    # the stand's zero offsets: the magnetic azimuth (and the true inclination) the probe
    # has when the stand reads 0; ACTUAL never shows them, the probe feels them
    azimuth_zero_deg: float = field(default=0.0, metadata=_range(-180, 180))
    inclination_zero_deg: float = field(default=0.0, metadata=_range(-10, 10))
    geometry: SimStandGeometry = field(default_factory=SimStandGeometry)
    # a magnetised seat: the field it adds (µT) in the frame of a probe as the seat holds
    # it; fixed to the seat, it turns with the stand's axes (a probe turned by hand in the
    # seat sees it turned)
    seat_field_ut: tuple[float, ...] = field(
        default=(0.0, 0.0, 0.0), metadata={"check": _components(3), **_range(-100, 100)}
    )
    # power-up positions and repeatability errors; None: fresh
    seed: int | None = field(default=None, metadata=_range(0, 2**63 - 1))
    # clock time a request takes, wire and stand (charged on the in-process virtual clock)
    reply_latency_s: float = field(default=0.002, metadata=_range(0, 1))
    faults: StandFaults = field(default_factory=StandFaults)


@dataclass(frozen=True)
class SimRecordsConfig:
    """Faults of the records' disk and clock on a simulated bench (``[sim.records]``): the
    records go to the real ``records_dir``, through a disk that has ``free_mb`` left (0:
    full before the run) or fills when the step ``full_at`` starts ("capture") or ends
    ("write:end"), and a wall clock stepped by ``clock_step_s`` (negative: back)."""

    free_mb: float | None = field(default=None, metadata=_range(0, 1_000_000))
    full_at: str | None = None
    clock_step_s: float = field(default=0.0, metadata=_range(-10 * 365 * 86400, 10 * 365 * 86400))


@dataclass(frozen=True)
class SleeveFaults:
    """Faults the simulated sleeve injects (``[sim.sleeve.faults]``), at clock times after
    its first COMMAND 1 (run); 0: never."""

    alarm_code: int = field(default=0, metadata=_range(0, 5))  # 2 heater, 3 cooler, 4 sensor
    alarm_after_s: float = field(default=0.0, metadata=_range(0, 1e6))
    silent_after_s: float = field(default=0.0, metadata=_range(0, 1e6))  # stops answering
    # the heater or cooler gives only this fraction of its rate (a weak sleeve: the probe
    # never gets to the plateau); 1: as rated
    power_fraction: float = field(default=1.0, metadata=_range(0, 1))


@dataclass(frozen=True)
class SimSleeveConfig:
    """The simulated TS-150 (``[sim.sleeve]``): its air and its limits, as the sheet says;
    held off, its air goes to the room's, ``[sim.probe] ambient_c``."""

    firmware: str = "1.3"
    max_heat_c_per_min: float = field(default=5.0, metadata=_range(0.1, 100))
    max_cool_c_per_min: float = field(default=2.0, metadata=_range(0.1, 100))
    air_lag_s: float = field(default=60.0, metadata=_range(1, 3600))
    # held off, the air drifts back to the room with this time constant
    passive_tau_s: float = field(default=1800.0, metadata=_range(1, 1e6))
    watchdog_s: float = field(default=30.0, metadata=_range(1, 3600))
    reply_latency_s: float = field(default=0.002, metadata=_range(0, 1))
    faults: SleeveFaults = field(default_factory=SleeveFaults)


@dataclass(frozen=True)
class ThermalConfig:
    """Temperature calibration in the sleeve (``rig thermal``, ``[thermal]``)."""

    points_c: tuple[float, ...] = field(
        default=(-10.0, 25.0, 60.0, 95.0, 130.0, 150.0), metadata=_range(-40, 175)
    )
    # where the validation poses are toured (default: between the plateaus)
    validation_points_c: tuple[float, ...] = field(
        default=(5.0, 80.0, 140.0), metadata=_range(-40, 175)
    )
    # the poses toured at each plateau (a pose set name or a path, as [calibration]'s): the
    # EOL's 10 leave the polynomials' azimuth out of its limit at the range's ends; the
    # validation poses are [calibration] validation_poses
    calibration_poses: str = "calibration-24"
    order: Literal["auto", "0", "1", "2", "3"] = "auto"  # of the polynomials in temperature
    # the probe has soaked when its own temperature is within this of the plateau and
    # changes by less than soak_rate_c_per_min; a soak that takes longer than soak_max_min
    # stops the run
    soak_tolerance_c: float = field(default=0.5, metadata=_range(0.01, 20))
    soak_rate_c_per_min: float = field(default=0.05, metadata=_range(0.001, 10))
    soak_max_min: float = field(default=90.0, metadata=_range(1, 1440))
    soak_poll_s: float = field(default=20.0, metadata=_range(0.1, 600))  # clock time
    # where the sleeve is brought before it is switched off, and the tolerance of it
    safe_c: float = field(default=40.0, metadata=_range(-40, 60))
    safe_tolerance_c: float = field(default=5.0, metadata=_range(0.1, 50))
    safe_max_min: float = field(default=60.0, metadata=_range(0, 1440))
    band_c: float = field(default=0.5, metadata=_range(0.01, 10))  # the sleeve's BAND
    # the probe's thermal time constant (the datasheet: 5 … 10 min), for the time bound
    probe_tau_s: float = field(default=420.0, metadata=_range(1, 1e5))


@dataclass(frozen=True)
class SimConfig:
    """The simulated bench (used with ``--sim``)."""

    # dry runs: clock seconds per wall second at most (0: as fast as the host can); the
    # clock time a run takes does not depend on it
    time_scale: float = field(default=20.0, metadata=_range(0, 1000))
    probe: SimProbeConfig = field(default_factory=SimProbeConfig)
    stand: SimStandConfig = field(default_factory=SimStandConfig)
    records: SimRecordsConfig = field(default_factory=SimRecordsConfig)
    sleeve: SimSleeveConfig = field(default_factory=SimSleeveConfig)


@dataclass(frozen=True)
class StationConfig:
    name: str = "sim-bench"
    records_dir: Path = field(default_factory=default_records_dir)
    stand: StandConfig = field(default_factory=StandConfig)
    probe: ProbeConfig = field(default_factory=ProbeConfig)
    sleeve: SleeveConfig = field(default_factory=SleeveConfig)
    capture: CaptureConfig = field(default_factory=CaptureConfig)
    limits: LimitsConfig = field(default_factory=LimitsConfig)
    earth: FieldConfig = field(default_factory=FieldConfig)
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)
    daemon: DaemonConfig = field(default_factory=DaemonConfig)
    operator: OperatorConfig = field(default_factory=OperatorConfig)
    records: RecordsConfig = field(default_factory=RecordsConfig)
    qualification: QualificationConfig = field(default_factory=QualificationConfig)
    station: StationInfoConfig = field(default_factory=StationInfoConfig)
    quality: QualityConfig = field(default_factory=QualityConfig)
    thermal: ThermalConfig = field(default_factory=ThermalConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    source: str = field(default=DEFAULT_FILE, metadata={"internal": True})
    # SHA-256 of the file's text: which version of the config a run used (None: built in)
    source_sha256: str | None = field(default=None, metadata={"internal": True})


def load(path: str | Path | None) -> StationConfig:
    """Load and validate ``station.toml``; ``None`` gives the built-in simulated bench.
    ``RIG_DATABASE_URL``, when set, is the central store whatever the file says."""
    if path is None:
        config = StationConfig()
    else:
        path = Path(path)
        where = str(path)
        try:
            with path.open("rb") as f:
                data = f.read(MAX_FILE_BYTES + 1)
        except OSError as exc:
            raise ConfigError(where, "", f"cannot read the file ({exc.strerror})") from exc
        if len(data) > MAX_FILE_BYTES:
            raise ConfigError(
                where, "", f"more than {MAX_FILE_BYTES // 1024} KiB: not a station config"
            )
        try:
            text = data.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise ConfigError(where, "", f"not UTF-8 text (byte {exc.start})") from None
        config = loads(text, where, base_dir=path.parent)
        records = config.records_dir
        if records.exists() and not records.is_dir():
            raise ConfigError(where, "records_dir", f"{records} exists and is not a directory")
    return with_environment(config, os.environ)


def with_environment(config: StationConfig, environ: Mapping[str, str]) -> StationConfig:
    url = environ.get(DATABASE_URL_ENV, "")
    if not url:
        return config
    _central_url(url, "records.central", DATABASE_URL_ENV)
    records = dataclasses.replace(config.records, central=url, central_from=DATABASE_URL_ENV)
    return dataclasses.replace(config, records=records)


def loads(text: str, where: str = "station.toml", base_dir: Path | None = None) -> StationConfig:
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(where, "", f"not valid TOML: {exc}") from exc
    except RecursionError:
        raise ConfigError(where, "", "not valid TOML: nested too deeply") from None
    config = _build(StationConfig, doc, "", where)
    records = config.records_dir
    certificate = config.qualification.certificate
    if base_dir is not None and not records.is_absolute():
        records = base_dir / records
    if base_dir is not None and certificate is not None and not certificate.is_absolute():
        certificate = base_dir / certificate
    digest = hashlib.sha256(text.encode("utf-8")).hexdigest()
    return dataclasses.replace(
        config, records_dir=records, source=where, source_sha256=digest,
        qualification=dataclasses.replace(config.qualification, certificate=certificate),
    )


def section(cls: type, table: Mapping[str, Any], path: str, where: str = "command line") -> Any:
    """Validate ``table`` as the section dataclass ``cls``, as the loader would (for
    command-line options that override a section: errors name ``path`` and ``where``)."""
    return _build(cls, table, path, where)


def _build(cls: type, table: Any, path: str, where: str) -> Any:
    if not isinstance(table, Mapping):
        raise ConfigError(where, path, f"expected a table, got {_kind(table)}")
    hints = typing.get_type_hints(cls)
    fields = dataclasses.fields(cls)
    known = {f.name: f for f in fields if not f.metadata.get("internal")}
    driver_table = next((f.name for f in fields if f.metadata.get("driver_table")), None)
    if driver_table is not None:
        table, settings = _driver_settings(cls, table, path, where)
    for key in table:
        if key not in known:
            raise ConfigError(
                where, _join(path, key), f"unknown key (expected one of: {', '.join(known)})"
            )
    kwargs = {
        name: _value(hints[name], table[name], _join(path, name), where, f.metadata)
        for name, f in known.items()
        if name in table
    }
    for name, value in kwargs.items():
        if check := known[name].metadata.get("check"):  # a value with its own structure
            check(value, _join(path, name), where)
    if driver_table is not None:
        kwargs[driver_table] = settings
    return cls(**kwargs)


def _driver_settings(
    cls: type, table: Mapping[str, Any], path: str, where: str
) -> tuple[Mapping[str, Any], Any]:
    """Split the driver's own table off ``table`` and validate it by the driver's schema
    (the driver is loaded through its entry point only when the section names one)."""
    from rig import drivers

    if "driver" not in table:
        return table, None
    name = table["driver"]
    key = _join(path, "driver")
    if not isinstance(name, str):
        raise ConfigError(where, key, f"expected a string, got {_kind(name)}")
    _driver_name(name, key, where)
    group = drivers.PROBE_GROUP if cls is ProbeConfig else drivers.STAND_GROUP
    try:
        plugin = drivers.find(group, name, f"{where}: {key}")
    except drivers.DriverMissing as exc:
        raise ConfigError(where, key, str(exc).removeprefix(f"{where}: {key}: ")) from None
    own = {f.name for f in dataclasses.fields(cls)}
    if name in own:
        raise ConfigError(where, key, f"a driver cannot be called {name!r}: that is a key")
    rest = {k: v for k, v in table.items() if k != name}
    if plugin.settings is None:
        if name in table:
            raise ConfigError(
                where, _join(path, name), f"driver {name!r} has no settings table of its own"
            )
        return rest, None
    return rest, _build(plugin.settings, table.get(name, {}), _join(path, name), where)


def _value(hint: Any, value: Any, path: str, where: str, meta: Mapping[str, Any]) -> Any:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        # TOML has no null: an optional key is simply left out. Try each alternative.
        alternatives = [a for a in args if a is not type(None)]
        errors = []
        for alt in alternatives:
            try:
                return _value(alt, value, path, where, meta)
            except ConfigError as exc:
                errors.append(exc.problem)
        raise ConfigError(where, path, " or ".join(errors))
    if origin is Literal:
        if value not in args:
            choices = ", ".join(repr(a) for a in args)
            raise ConfigError(where, path, f"expected one of {choices}, got {value!r}")
        return value
    if dataclasses.is_dataclass(hint):
        return _build(hint, value, path, where)
    if origin is tuple and args[1:] == (...,):
        # a TOML array, or the tuple a validated section already holds (revalidated)
        if not isinstance(value, list | tuple):
            raise ConfigError(where, path, f"expected an array, got {_kind(value)}")
        return tuple(_value(args[0], v, f"{path}[{i}]", where, meta) for i, v in enumerate(value))
    if origin is dict:
        if not isinstance(value, Mapping):
            raise ConfigError(where, path, f"expected a table, got {_kind(value)}")
        return dict(value)
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(where, path, f"expected true or false, got {_kind(value)}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(where, path, f"expected an integer, got {_kind(value)}")
        return _check_range(value, path, where, meta)
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(where, path, f"expected a number, got {_kind(value)}")
        if isinstance(value, int) and abs(value) > 2**53:  # float() would round or overflow
            raise ConfigError(where, path, f"expected a number, got {value} (too large)")
        if not math.isfinite(value):
            raise ConfigError(where, path, f"expected a finite number, got {value}")
        return _check_range(float(value), path, where, meta)
    if hint is datetime.date:
        if isinstance(value, datetime.date) and not isinstance(value, datetime.datetime):
            return value
        if isinstance(value, str):
            with contextlib.suppress(ValueError):
                return datetime.date.fromisoformat(value)
        raise ConfigError(where, path, f"expected a date YYYY-MM-DD, got {_kind(value)}")
    if hint in (str, Path):
        if not isinstance(value, str):
            raise ConfigError(where, path, f"expected a string, got {_kind(value)}")
        return hint(value)
    raise TypeError(f"config field {path} has an unsupported type {hint!r}")  # a bug, not input


def _check_range(value: float, path: str, where: str, meta: Mapping[str, Any]) -> Any:
    lo, hi = meta.get("min"), meta.get("max")
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        raise ConfigError(where, path, f"expected a value in {lo} … {hi}, got {value}")
    return value


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def _kind(value: Any) -> str:
    if isinstance(value, bool):
        return f"a boolean ({str(value).lower()})"
    if isinstance(value, Mapping):
        return "a table"
    if isinstance(value, list):
        return "an array"
    return f"{type(value).__name__} {value!r}"


def to_toml(config: StationConfig) -> str:
    """The effective configuration as station.toml text (unset optional keys commented
    out, secrets masked), so a user sees every setting and its current value; ``loads``
    reads it back."""
    lines: list[str] = []
    _emit(config, "", lines)
    return "\n".join(lines).strip() + "\n"


def _emit(section: Any, path: str, lines: list[str]) -> None:
    tables = []
    if path:
        lines += ["", f"[{path}]"]
    for f in dataclasses.fields(section):
        if f.metadata.get("driver_table") and getattr(section, f.name) is not None:
            tables.append((section.driver, getattr(section, f.name)))  # [probe.NAME]
            continue
        if f.metadata.get("internal"):
            continue
        value = getattr(section, f.name)
        if dataclasses.is_dataclass(value) or isinstance(value, dict):
            tables.append((f.name, value))
        elif value is None:
            lines.append(f"# {f.name} =  (not set)")
        elif mask := f.metadata.get("secret"):  # shown, never its credentials
            lines.append(f"{f.name} = {_toml_value(mask(value))}")
        else:
            lines.append(f"{f.name} = {_toml_value(value)}")
    for name, value in tables:
        sub = _join(path, name)
        if isinstance(value, dict):
            lines += ["", f"[{sub}]"]
            lines += [f"{k} = {_toml_value(v)}" for k, v in value.items()]
        else:
            _emit(value, sub, lines)


def _toml_value(value: Any) -> str:
    if isinstance(value, datetime.date):
        return value.isoformat()  # a TOML date
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, Mapping):
        return "{ " + ", ".join(f"{k} = {_toml_value(v)}" for k, v in value.items()) + " }"
    text = str(value).replace("\\", "\\\\").replace('"', '\\"')
    return f'"{text}"'
