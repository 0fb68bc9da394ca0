"""The procedures' sections: capture, limits, the Earth field, the calibration, the
qualification, the intermediate checks and the temperature calibration."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from rig.config.schema import bounds, probe_serial
from rig.errors import ConfigError


def _window_samples(value: int, path: str, where: str) -> None:
    if value < 4:
        raise ConfigError(
            where, path, f"{value} samples can never pass: stillness is judged from the two "
            "halves of the window, so it takes at least 4 (2 per half)"
        )


_SAMPLES = {**bounds(1, 100_000), "check": _window_samples}


@dataclass(frozen=True)
class CaptureConfig:
    """How each pose is captured."""

    samples_per_pose: int = field(default=50, metadata=_SAMPLES)  # a calibration pose
    validation_samples_per_pose: int = field(default=20, metadata=_SAMPLES)
    settle_window_samples: int = field(default=20, metadata=bounds(3, 10_000))
    settle_max_s: float = field(default=5.0, metadata=bounds(0, 600))
    retries_per_pose: int = field(default=1, metadata=bounds(0, 10))
    # a window may miss this fraction of its samples (a missing sample biases nothing)
    max_drop_fraction: float = field(default=0.05, metadata=bounds(0, 0.5))
    # stand time a whole run may take before it ends as an error (0: no limit)
    run_budget_s: float = field(default=900.0, metadata=bounds(0, 86_400))
    keep_samples: bool = False  # also keep every raw sample (samples.csv beside the captures)
    # before a pose, when the probe's temperature (over the poses just captured) moves faster
    # than this, wait until it does not, for at most thermal_wait_max_s per run (0: never)
    max_temperature_rate_c_per_min: float = field(default=0.2, metadata=bounds(0, 100))
    thermal_wait_max_s: float = field(default=120.0, metadata=bounds(0, 86_400))


@dataclass(frozen=True)
class LimitsConfig:
    """Verification limits (± degrees) and the azimuth-check bound (calib.qc.Limits)."""

    inclination_deg: float = field(default=0.1, metadata=bounds(0, 90))
    azimuth_deg: float = field(default=1.5, metadata=bounds(0, 180))
    toolface_deg: float = field(default=0.5, metadata=bounds(0, 180))
    azimuth_max_inclination_deg: float = field(default=80.0, metadata=bounds(0, 90))
    toolface_max_inclination_deg: float = field(default=80.0, metadata=bounds(0, 90))
    gravity_g: float = field(default=0.005, metadata=bounds(0, 1))  # | |G| − 1 g |
    field_fraction: float = field(default=0.01, metadata=bounds(0, 1))  # | |B| − F | / F
    dip_deg: float = field(default=0.5, metadata=bounds(0, 90))  # against the reference dip
    # "simple": |error| ≤ limit; "guarded": |error| + U ≤ limit (U expanded, k = 2)
    decision: Literal["simple", "guarded"] = "simple"
    # above this fraction of a limit, a quantity's U leaves it "too uncertain to judge"
    # (never pass, never fail); 0.25 is the customary 4:1 of tolerance to uncertainty
    max_u_fraction: float = field(default=0.25, metadata=bounds(0, 10))
    # the fit step's limits on the stand's zero offsets the fit estimates
    stand_azimuth_zero_deg: float = field(default=1.0, metadata=bounds(0, 180))
    stand_inclination_zero_deg: float = field(default=0.25, metadata=bounds(0, 90))


@dataclass(frozen=True)
class FieldConfig:
    """The local Earth field at the station. The dip is always estimated by the fit; a
    dip or total field given here is a check of the fit, with these tolerances."""

    dip_deg: float | None = field(default=None, metadata=bounds(-90, 90))
    total_field_ut: float | None = field(default=None, metadata=bounds(1, 200))
    dip_tolerance_deg: float = field(default=0.25, metadata=bounds(0, 90))
    # the total field the probe shows through its nominal sensitivity (0x2100) against
    # total_field_ut, as a fraction: the probe type's sensitivity spread
    total_field_tolerance_fraction: float = field(default=0.10, metadata=bounds(0, 1))


@dataclass(frozen=True)
class CalibrationConfig:
    method: Literal["two-stage", "paper"] = "two-stage"
    # a pose set name in procedures/posesets, or a path; of a file whose poses have roles,
    # the poses of that role
    calibration_poses: str = "default"
    validation_poses: str = "default"
    # each consistency test of the fit (a pose, a change point, the χ² of the whole fit)
    # fires on clean captures with this probability
    false_alarm_probability: float = field(default=1e-4, metadata=bounds(1e-12, 0.1))
    # 1σ of each stand axis' true angle about its read-back, per move (the noise model)
    stand_repeatability_deg: float = field(default=0.003, metadata=bounds(0, 1))
    # times the EOL recaptures the poses the fit names inconsistent and fits again
    recaptures: int = field(default=2, metadata=bounds(0, 10))
    # the probe model's per-sample noise (1σ per axis; 0: unknown): an axis noisier than
    # calib.noise.NOISY_RATIO times this is refused, as one that noisy against its sensor's
    # other axes always is
    expected_acc_noise_mg: float = field(default=0.0, metadata=bounds(0, 1000))
    expected_mag_noise_ut: float = field(default=0.0, metadata=bounds(0, 100))


@dataclass(frozen=True)
class QualificationConfig:
    """Station qualification with a master probe (``[qualification]``, `rig qualify`).

    With ``master_serial`` set the station requires it: an EOL runs only on a passing
    qualification younger than ``max_age_h`` (else refused, or with ``on_stale = "warn"``
    run with a warning). Without it an EOL applies a valid qualification when there is one
    and runs as before when there is none."""

    master_serial: str | None = field(default=None, metadata={"check": probe_serial})
    # the master probe's certificate: its coefficients against its housing (a
    # rig-coefficients/1 file; relative: to the station config); --sim makes one
    certificate: Path | None = None
    max_age_h: float = field(default=24.0, metadata=bounds(0.01, 8760))
    on_stale: Literal["refuse", "warn"] = "refuse"  # stale, failed or no qualification
    poses: str = "default"  # the pose set captured in each orientation (all its poses)
    revisits: int = field(default=6, metadata=bounds(0, 100))  # poses visited again, per half
    # samples averaged per pose: the stand's repeatability (3 mdeg) is measured against
    # the noise of the averages (0.5 mg per sample: 2 mdeg of INC at 200)
    samples_per_pose: int = field(default=200, metadata=bounds(4, 100_000))
    # limits of a passing qualification
    max_tilt_deg: float = field(default=1.0, metadata=bounds(0, 10))  # the seat's tilt
    max_tilt_se_deg: float = field(default=0.01, metadata=bounds(0, 10))  # its standard error
    turn_tolerance_deg: float = field(default=10.0, metadata=bounds(0, 90))  # 180° ± this
    max_repeatability_mdeg: float = field(default=10.0, metadata=bounds(0, 1000))  # per axis
    # the master probe against its certificate: the largest error anywhere
    drift_inclination_deg: float = field(default=0.02, metadata=bounds(0, 90))
    drift_toolface_deg: float = field(default=0.1, metadata=bounds(0, 180))
    drift_azimuth_deg: float = field(default=0.1, metadata=bounds(0, 180))
    # the field a magnetised seat adds, in the probe's frame (hard iron, |vector|): every
    # probe calibrated in the seat takes it for its own bias (0.1 µT: ~0.3° of AZ)
    max_seat_field_nt: float = field(default=50.0, metadata=bounds(0, 1e5))
    # gauge study (rig qualify --repeat N): repeatability of a measurement over its tolerance
    grr_limit_percent: float = field(default=30.0, metadata=bounds(0, 100))  # AIAG: > 30 % refused


def _shift_start(value: tuple[str, ...], path: str, where: str) -> None:
    for k, text in enumerate(value):
        hours, sep, minutes = text.partition(":")
        if not (sep and hours.isdigit() and minutes.isdigit() and len(minutes) == 2
                and int(hours) < 24 and int(minutes) < 60 and text.isascii()):
            raise ConfigError(where, f"{path}[{k}]", f"expected a time HH:MM, got {text!r}")


@dataclass(frozen=True)
class ChecksConfig:
    """Intermediate checks with a check standard between qualifications (``[checks]``,
    `rig check`). A station config with this table checks itself (``enabled``, unless it
    says ``enabled = false``); without it nothing is checked, as before."""

    enabled: bool = False
    # the check standard: [qualification] master_serial unless a dedicated probe is named,
    # with its coefficients against its housing (rig-coefficients/1 in µT; relative: to the
    # station config; default: the master's certificate)
    standard_serial: str | None = field(default=None, metadata={"check": probe_serial})
    standard_certificate: Path | None = None
    poses: str = "check"  # the check's pose set (procedures/posesets/check.toml)
    samples_per_pose: int = field(default=100, metadata=_SAMPLES)
    # when a check is due: after this many EOLs with a verdict (0: never by count), this
    # long after the last one (0: never by time), at the first EOL after `rig serve`
    # starts or a shift begins (local times "06:00"); always after a stand alarm or an
    # emergency stop, a device reconnect or a seat warning
    every_runs: int = field(default=25, metadata=bounds(0, 100_000))
    every_hours: float = field(default=8.0, metadata=bounds(0, 8760))
    at_start: bool = True
    shift_starts: tuple[str, ...] = field(default=(), metadata={"check": _shift_start})
    on_due: Literal["refuse", "warn"] = "refuse"  # an EOL that is due a check
    # a clean station fails a check with this probability; a seat field this large must
    # be seen (the check's own sensitivity is judged against it)
    false_alarm_probability: float = field(default=0.01, metadata=bounds(1e-9, 0.5))
    detect_seat_field_nt: float = field(default=100.0, metadata=bounds(0, 1e5))
    # limits on the change since the qualification (left out: derived from the
    # qualification's and the fit's limits, rig.records.checks.limits)
    seat_field_nt: float | None = field(default=None, metadata=bounds(0, 1e5))
    seat_tilt_deg: float | None = field(default=None, metadata=bounds(0, 10))
    stand_azimuth_zero_deg: float | None = field(default=None, metadata=bounds(0, 180))
    stand_inclination_zero_deg: float | None = field(default=None, metadata=bounds(0, 90))
    stand_axis_tilt_deg: float | None = field(default=None, metadata=bounds(0, 10))
    stand_encoder_scale_ppm: float | None = field(default=None, metadata=bounds(0, 1e5))


@dataclass(frozen=True)
class ThermalConfig:
    """Temperature calibration in the sleeve (``rig thermal``, ``[thermal]``)."""

    points_c: tuple[float, ...] = field(
        default=(-10.0, 25.0, 60.0, 95.0, 130.0, 150.0), metadata=bounds(-40, 175)
    )
    # where the validation poses are toured (default: between the plateaus)
    validation_points_c: tuple[float, ...] = field(
        default=(5.0, 80.0, 140.0), metadata=bounds(-40, 175)
    )
    # the poses toured at each plateau (a pose set name or a path, as [calibration]'s): the
    # EOL's 10 leave the polynomials' azimuth out of its limit at the range's ends; the
    # validation poses are [calibration] validation_poses
    calibration_poses: str = "calibration-24"
    order: Literal["auto", "0", "1", "2", "3"] = "auto"  # of the polynomials in temperature
    # the probe has soaked when its own temperature is within this of the plateau and
    # changes by less than soak_rate_c_per_min; a soak that takes longer than soak_max_min
    # stops the run
    soak_tolerance_c: float = field(default=0.5, metadata=bounds(0.01, 20))
    soak_rate_c_per_min: float = field(default=0.05, metadata=bounds(0.001, 10))
    soak_max_min: float = field(default=90.0, metadata=bounds(1, 1440))
    soak_poll_s: float = field(default=20.0, metadata=bounds(0.1, 600))  # clock time
    # where the sleeve is brought before it is switched off, and the tolerance of it
    safe_c: float = field(default=40.0, metadata=bounds(-40, 60))
    safe_tolerance_c: float = field(default=5.0, metadata=bounds(0.1, 50))
    safe_max_min: float = field(default=60.0, metadata=bounds(0, 1440))
    band_c: float = field(default=0.5, metadata=bounds(0.01, 10))  # the sleeve's BAND
    # the probe's thermal time constant (the datasheet: 5 … 10 min), for the time bound and
    # a sweep's turns
    probe_tau_s: float = field(default=420.0, metadata=bounds(1, 1e5))
    # "sweep": the sleeve ramps over points_c's range (cold end first, then up) while the
    # stand tours again and again (a quarter of the plateaus' chamber time, as accurate or
    # more: README, "Temperature calibration"); "plateaus": soak at each of points_c and
    # tour there
    method: Literal["plateaus", "sweep"] = "sweep"
    # a sweep: the thermometer's expected lag behind the sensors (its control corrects the
    # probe's reading with it; the fit estimates the lag itself), a full tour of the
    # calibration poses every sweep_step_c, the lag's uncertainty leaving at most
    # sweep_temperature_error_c in a row's temperature (these choose the heating rate),
    # windows of sweep_samples_per_pose, over once the probe is sweep_return_c past its peak
    thermometer_lag_s: float = field(default=30.0, metadata=bounds(0, 3600))
    sweep_step_c: float = field(default=5.0, metadata=bounds(0.1, 100))
    sweep_temperature_error_c: float = field(default=0.5, metadata=bounds(0.01, 20))
    sweep_samples_per_pose: int = field(default=20, metadata=bounds(4, 100_000))
    sweep_return_c: float = field(default=3.0, metadata=bounds(0, 50))
