"""The simulated bench's sections (``[sim]``): the probe, the stand, the sleeve, the
records' disk, and the faults each injects."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from rig.config.schema import bounds, components, probe_serial


@dataclass(frozen=True)
class ProbeFaults:
    """Faults the simulated probe injects (``[sim.probe.faults]``); all off by default."""

    drop_rate: float = field(default=0.0, metadata=bounds(0, 1))  # streamed frames lost
    corrupt_rate: float = field(default=0.0, metadata=bounds(0, 1))  # serial frames garbled
    reboot_after_samples: int | None = field(default=None, metadata=bounds(1, 10**9))  # once
    torn_write_bytes: int | None = field(default=None, metadata=bounds(0, 119))  # power loss
    power_off_s: float = field(default=2.0, metadata=bounds(0, 3600))  # after it; 0: stays off
    busy_requests: int = field(default=0, metadata=bounds(0, 10**6))  # refused "busy" first
    serial_number: int | None = field(default=None, metadata=bounds(0, 0xFFFF_FFFF))  # 0x1018:04
    # 0x2001's gravity x reads this much off: the sanity check after a write fails
    calibrated_offset_g: float = field(default=0.0, metadata=bounds(-10, 10))


_CHANNEL = Literal["", "acc_x", "acc_y", "acc_z", "mag_x", "mag_y", "mag_z"]


@dataclass(frozen=True)
class SimProbeConfig:
    """The simulated INC-3AM (``[sim.probe]``); its errors are drawn from its serial."""

    serial: str = field(default="PR-000123", metadata={"check": probe_serial})
    firmware: str = "2.5.0"  # 2.5: takes layout-2 (temperature) blocks; "2.4.1" does not
    acc_noise_mg: float = field(default=0.5, metadata=bounds(0, 1000))  # per sample, 1 σ
    mag_noise_ut: float = field(default=0.05, metadata=bounds(0, 100))
    ambient_c: float = field(default=25.0, metadata=bounds(-40, 125))
    warmup_c: float = field(default=0.0, metadata=bounds(-50, 100))  # rise after power-up
    warmup_tau_s: float = field(default=600.0, metadata=bounds(1, 1e6))
    # the sensors against their temperature T, about ambient_c (at ambient they are the
    # serial's drawn truth): each axis' bias, scale and the triad's misalignment move by up
    # to these per °C, plus quadratic and cubic terms of up to drift_curvature of that over
    # 80 °C (smooth: a cubic, as the datasheet says), drawn from the serial
    acc_drift_mg_per_c: float = field(default=0.05, metadata=bounds(0, 100))  # bias, per axis
    mag_drift_ut_per_c: float = field(default=0.005, metadata=bounds(0, 100))
    acc_scale_ppm_per_c: float = field(default=100.0, metadata=bounds(0, 10_000))
    mag_scale_ppm_per_c: float = field(default=200.0, metadata=bounds(0, 10_000))
    misalignment_mdeg_per_c: float = field(default=1.0, metadata=bounds(0, 1000))
    drift_curvature: float = field(default=0.3, metadata=bounds(0, 1))
    # the probe's own temperature follows the air around it (room: ambient_c; a simulated
    # sleeve's air) with this time constant; warmup_c is its self-heating on top
    thermal_tau_s: float = field(default=420.0, metadata=bounds(1, 1e5))
    # the probe's thermometer (0x2000:07) lags its sensors' dies, which follow the probe's
    # temperature: first order, this time constant (0: no lag)
    thermometer_lag_s: float = field(default=30.0, metadata=bounds(0, 3600))
    # vibration: time-correlated noise on the accelerometer (1σ per axis, g-frame mg),
    # an Ornstein–Uhlenbeck process of this correlation time (0: off)
    vibration_mg: float = field(default=0.0, metadata=bounds(0, 1000))
    vibration_correlation_s: float = field(default=0.05, metadata=bounds(1e-4, 1e4))
    # an axis that reads stuck_counts whatever it sees, or one noisy_factor times as noisy
    # ("acc_x" … "mag_z"; "": none)
    stuck_axis: _CHANNEL = ""
    stuck_counts: int = field(default=0, metadata=bounds(-32768, 32767))
    noisy_axis: _CHANNEL = ""
    noisy_factor: float = field(default=10.0, metadata=bounds(1, 1e4))
    state_dir: Path | None = None  # EEPROM images, a file per serial; <records_dir>/.sim-probe
    # clock time a request takes, wire and probe (charged on the in-process virtual clock)
    reply_latency_s: float = field(default=0.001, metadata=bounds(0, 1))
    faults: ProbeFaults = field(default_factory=ProbeFaults)


_AXIS = Literal["", "azimuth", "inclination", "toolface"]


@dataclass(frozen=True)
class StandFaults:
    """Faults the simulated stand injects (``[sim.stand.faults]``); all off by default.

    Request faults count every request from the start (or from when faults are set);
    move faults count moves (a GLOBAL_COMMAND start or an axis COMMAND move)."""

    no_reply_every: int = field(default=0, metadata=bounds(0, 10**6))  # 1: never answers
    exception_every: int = field(default=0, metadata=bounds(0, 10**6))  # not executed, instead:
    exception_code: Literal[1, 2, 3, 4, 5, 6, 7, 8, 10, 11] = 6
    stall_axis: _AXIS = ""  # jams whenever it reaches stall_at_deg: alarm 2 (stall)
    stall_at_deg: float = field(default=0.0, metadata=bounds(-1e6, 1e6))
    alarm_axis: _AXIS = ""  # an alarm on this axis during move number alarm_on_move
    alarm_code: int = field(default=3, metadata=bounds(1, 3))  # over-travel, stall, drive fault
    alarm_on_move: int = field(default=1, metadata=bounds(1, 10**6))
    estop_on_move: int = field(default=0, metadata=bounds(0, 10**6))  # 0: never
    at_fraction: float = field(default=0.5, metadata=bounds(0, 1))  # of that move's duration
    # during move number readback_error_on_move (until the next), this axis' encoder reads
    # readback_error_deg more than the axis truly is: ACTUAL is the target, the probe is
    # not there (0: never)
    readback_error_on_move: int = field(default=0, metadata=bounds(0, 10**6))
    readback_error_axis: _AXIS = "inclination"
    readback_error_deg: float = field(default=0.0, metadata=bounds(-180, 180))
    # at the start of move number slip_on_move the probe turns in its seat by this rotation
    # vector (probe frame, degrees) and stays turned (0: never)
    slip_on_move: int = field(default=0, metadata=bounds(0, 10**6))
    slip_x_deg: float = field(default=0.0, metadata=bounds(-10, 10))
    slip_y_deg: float = field(default=0.0, metadata=bounds(-10, 10))
    slip_z_deg: float = field(default=0.0, metadata=bounds(-10, 10))
    # during these moves (from each one's start to the next move) an extra magnetic field
    # (world frame: north, east, down, µT) is at the stand: steel or a current near it
    disturbance_on_moves: tuple[int, ...] = field(default=(), metadata=bounds(1, 10**6))
    disturbance_north_ut: float = field(default=0.0, metadata=bounds(-100, 100))
    disturbance_east_ut: float = field(default=0.0, metadata=bounds(-100, 100))
    disturbance_down_ut: float = field(default=0.0, metadata=bounds(-100, 100))


@dataclass(frozen=True)
class SimEncoderScale:
    """Each encoder's scale error, ppm (``[sim.stand.geometry.encoder_scale_ppm]``): the
    axis truly turns the read-back angle × (1 + ppm·10⁻⁶) (continuous axes as read, 0 …
    360°)."""

    azimuth: float = field(default=0.0, metadata=bounds(-1e5, 1e5))
    inclination: float = field(default=0.0, metadata=bounds(-1e5, 1e5))
    toolface: float = field(default=0.0, metadata=bounds(-1e5, 1e5))


@dataclass(frozen=True)
class SimStandGeometry:
    """The simulated stand's geometry (``[sim.stand.geometry]``, calib.stand): the small
    rotation between the azimuth and the inclination axis (about x: the inclination axis
    off perpendicular to the azimuth axis; about z: an azimuth zero), the one between the
    inclination and the toolface axis (about y: an inclination zero; about z: the toolface
    axis off perpendicular to the inclination axis), degrees, and the encoders' scale."""

    inclination_axis_tilt_deg: tuple[float, ...] = field(
        default=(0.0, 0.0), metadata={"check": components(2), **bounds(-5, 5)}
    )
    toolface_axis_tilt_deg: tuple[float, ...] = field(
        default=(0.0, 0.0), metadata={"check": components(2), **bounds(-5, 5)}
    )
    encoder_scale_ppm: SimEncoderScale = field(default_factory=SimEncoderScale)


@dataclass(frozen=True)
class SimStandConfig:
    """The simulated RS-3 (``[sim.stand]``): its mechanics, as a real stand is imperfect."""

    repeatability_mdeg: float = field(default=3.0, metadata=bounds(0, 1000))  # 1 σ per move
    ringing_mdeg: float = field(default=5.0, metadata=bounds(0, 1000))  # after each stop
    ringing_hz: float = field(default=6.0, metadata=bounds(0.1, 100))
    ringing_decay_s: float = field(default=0.2, metadata=bounds(0.001, 10))  # 1/e; gone in ~5×
    # the probe sits rotated in its mount by this rotation vector (probe frame), degrees
    mount_tilt_x_deg: float = field(default=0.0, metadata=bounds(-10, 10))
    mount_tilt_y_deg: float = field(default=0.0, metadata=bounds(-10, 10))
    mount_tilt_z_deg: float = field(default=0.0, metadata=bounds(-10, 10))
    # the stand's zero offsets: the magnetic azimuth (and the true inclination) the probe
    # has when the stand reads 0; ACTUAL never shows them, the probe feels them
    azimuth_zero_deg: float = field(default=0.0, metadata=bounds(-180, 180))
    inclination_zero_deg: float = field(default=0.0, metadata=bounds(-10, 10))
    geometry: SimStandGeometry = field(default_factory=SimStandGeometry)
    # a magnetised seat: the field it adds (µT) in the frame of a probe as the seat holds
    # it; fixed to the seat, it turns with the stand's axes (a probe turned by hand in the
    # seat sees it turned)
    seat_field_ut: tuple[float, ...] = field(
        default=(0.0, 0.0, 0.0), metadata={"check": components(3), **bounds(-100, 100)}
    )
    # power-up positions and repeatability errors; None: fresh
    seed: int | None = field(default=None, metadata=bounds(0, 2**63 - 1))
    # clock time a request takes, wire and stand (charged on the in-process virtual clock)
    reply_latency_s: float = field(default=0.002, metadata=bounds(0, 1))
    faults: StandFaults = field(default_factory=StandFaults)


@dataclass(frozen=True)
class SimRecordsConfig:
    """Faults of the records' disk and clock on a simulated bench (``[sim.records]``): the
    records go to the real ``records_dir``, through a disk that has ``free_mb`` left (0:
    full before the run) or fills when the step ``full_at`` starts ("capture") or ends
    ("write:end"), and a wall clock stepped by ``clock_step_s`` (negative: back)."""

    free_mb: float | None = field(default=None, metadata=bounds(0, 1_000_000))
    full_at: str | None = None
    clock_step_s: float = field(default=0.0, metadata=bounds(-10 * 365 * 86400, 10 * 365 * 86400))


@dataclass(frozen=True)
class SleeveFaults:
    """Faults the simulated sleeve injects (``[sim.sleeve.faults]``), at clock times after
    its first COMMAND 1 (run); 0: never."""

    alarm_code: int = field(default=0, metadata=bounds(0, 5))  # 2 heater, 3 cooler, 4 sensor
    alarm_after_s: float = field(default=0.0, metadata=bounds(0, 1e6))
    silent_after_s: float = field(default=0.0, metadata=bounds(0, 1e6))  # stops answering
    # the heater or cooler gives only this fraction of its rate (a weak sleeve: the probe
    # never gets to the plateau); 1: as rated
    power_fraction: float = field(default=1.0, metadata=bounds(0, 1))


@dataclass(frozen=True)
class SimSleeveConfig:
    """The simulated TS-150 (``[sim.sleeve]``): its air and its limits, as the sheet says;
    held off, its air goes to the room's, ``[sim.probe] ambient_c``."""

    firmware: str = "1.3"
    max_heat_c_per_min: float = field(default=5.0, metadata=bounds(0.1, 100))
    max_cool_c_per_min: float = field(default=2.0, metadata=bounds(0.1, 100))
    air_lag_s: float = field(default=60.0, metadata=bounds(1, 3600))
    # held off, the air drifts back to the room with this time constant
    passive_tau_s: float = field(default=1800.0, metadata=bounds(1, 1e6))
    watchdog_s: float = field(default=30.0, metadata=bounds(1, 3600))
    reply_latency_s: float = field(default=0.002, metadata=bounds(0, 1))
    faults: SleeveFaults = field(default_factory=SleeveFaults)


@dataclass(frozen=True)
class SimConfig:
    """The simulated bench (used with ``--sim``)."""

    # dry runs: clock seconds per wall second at most (0: as fast as the host can); the
    # clock time a run takes does not depend on it
    time_scale: float = field(default=20.0, metadata=bounds(0, 1000))
    probe: SimProbeConfig = field(default_factory=SimProbeConfig)
    stand: SimStandConfig = field(default_factory=SimStandConfig)
    records: SimRecordsConfig = field(default_factory=SimRecordsConfig)
    sleeve: SimSleeveConfig = field(default_factory=SimSleeveConfig)
