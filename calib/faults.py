"""Faults a line meets, on synthetic captures, and the campaign that measures how the
calibrator handles them (``rig calib bench --faults``).

Fault kinds (``Fault``):

- ``misread``: the stand reads one pose back wrong by ``size`` degrees on one axis (the
  probe was where it should be);
- ``slip``: the probe turns ``size`` degrees in its seat (about a random axis) before the
  k-th pose, k drawn from the middle half of the tour, and stays turned;
- ``disturbance``: a magnetic disturbance of ``size`` µT (random direction) at one pose;
- ``dip`` / ``field``: the station's reference dip given ``size`` degrees wrong, or its
  total field wrong by the fraction ``size``;
- ``stand``: the stand's geometry off (calib.stand: an axis not perpendicular to the one
  before it, an encoder's scale): on a station whose qualification measured it
  (``qualified``: the fit holds the geometry, measured with a qualification's standard
  errors, ``QUALIFICATION_SE``) or on one without (the fit holds the ideal stand);
- the probe's own noise, simulated sample by sample (``BenchSettings.samples_per_pose``,
  each pose's mean, sample std and standard error as the station computes them,
  calib.noise): ``vibration`` — the accelerometer's pose means scatter ``size`` times
  their independent-sample error (time-correlated noise, an AR(1) of correlation
  ``VIBRATION_CORRELATION_SAMPLES``), which the probe should pass; ``stuck`` — the
  ``axis`` (``acc_x`` … ``mag_z``) reads one value; ``clipped`` — it is clipped at a rail
  a quarter of the poses are beyond; ``noisy`` — it is ``size`` times as noisy;
  ``temperature`` — the probe warms by ``size`` °C over the tour, its biases drifting
  (``DRIFT_MG_PER_C``, ``DRIFT_UT_PER_C``, random directions);
- ``seat``: a magnetised seat, a field of ``size`` µT (random direction) fixed in the
  probe's frame at every pose: no EOL can tell it from the probe's own bias (only the
  qualification can, ``rig qualify``), so what it passes is silently bad;
- ``clean``: none; any of them on a stand whose zero offsets are ``offsets_deg``.

Each case also scores the refusals: whether the first names the right cause
(``EXPECTED_CAUSE``) and how many name no pose (only a wrong reference field has none).

For each simulated probe (``calib.synthetic``) the campaign captures the calibration
poses with the fault, noise on each mean and the stand's repeatability, fits, and when
the fit names inconsistent poses recaptures them (fresh noise, the one-off fault gone,
a turn in the seat still there) and fits again, up to ``recaptures`` times — as the EOL
does. Each accepted fit is scored on the bench's validation grid against the probe's
truth (azimuth against magnetic north). Per case it reports the detection rate (the fit
refused the faulty captures), how often the refusal named the right pose or change
point, the rate of silently bad coefficients (accepted, and outside the accuracy targets
``BAD_INC_DEG`` / ``BAD_AZ_DEG``), the false refusal rate on clean probes and the
accuracy of what was accepted, after healing.
"""

from __future__ import annotations

import typing
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from calib import frames
from calib.bench import (
    BenchSettings,
    cramer_rao,
    fit_options,
    truth_errors,
    validation_grid,
)
from calib.errors import (
    CalibrationError,
    FieldMismatchError,
    InconsistentPoseError,
    ProbeMovedError,
    StandGeometryError,
)
from calib.fit import KnownGeometry, fit
from calib.frames import rotvec_matrix
from calib.noise import (
    ar1_variance_factor,
    mean_standard_error,
    pooled_effective_samples,
    variance_factor,
)
from calib.quantities import AZ, INC
from calib.stand import IDEAL, StandGeometry
from calib.stand import rotation as stand_rotation
from calib.synthetic import ProbeTruth, draw_probe_truth

BAD_INC_DEG = 0.03  # the clean-data accuracy targets: beyond them, coefficients are bad
BAD_AZ_DEG = 0.15
AXES = ("azimuth", "inclination", "toolface")

Kind = Literal[
    "clean", "misread", "slip", "disturbance", "dip", "field", "stand", "seat",
    "vibration", "stuck", "clipped", "noisy", "temperature",
]
KINDS: tuple[str, ...] = typing.get_args(Kind)
SAMPLED = ("vibration", "stuck", "clipped", "noisy", "temperature")
CHANNELS = ("acc_x", "acc_y", "acc_z", "mag_x", "mag_y", "mag_z")
VIBRATION_CORRELATION_SAMPLES = 5.0  # e^(-1/5) from one sample to the next
DRIFT_MG_PER_C = 0.2  # the temperature fault's bias drift, per axis
DRIFT_UT_PER_C = 0.02
# the cause a refusal of each fault should name (calib.errors.CAUSES; None: the reference
# field's refusal, FieldMismatchError, which names no pose)
EXPECTED_CAUSE = {
    "misread": "stand read-back", "slip": "seat turn", "disturbance": "magnetic disturbance",
    "stand": "stand geometry", "vibration": "vibration", "stuck": "stuck axis",
    "clipped": "clipped axis", "noisy": "noisy axis", "temperature": "temperature",
    "dip": None, "field": None, "seat": "magnetic seat",
}
# 1σ of a qualification's geometry (`rig qualify` on the default pose set, 200 samples per
# pose, both halves): the inclination and toolface axis tilts (degrees), the encoder scales
QUALIFICATION_SE = (0.001, 0.001, (20.0, 10.0, 10.0))


@dataclass(frozen=True)
class Fault:
    kind: Kind = "clean"
    size: float = 0.0  # degrees (misread, slip, dip), µT (disturbance), fraction (field)
    axis: str = ""  # misread: azimuth, inclination or toolface
    offsets_deg: tuple[float, float] = (0.0, 0.0)  # the stand's azimuth and inclination zero
    geometry: StandGeometry = IDEAL  # stand: the stand's true geometry
    qualified: bool = False  # stand: the fit holds the geometry a qualification measured

    @property
    def faulty(self) -> bool:
        """A fault the fit should refuse (a qualified stand's probes are good ones, so are
        those of a vibrating stand: their noise is what the captures say)."""
        return self.kind not in ("clean", "vibration") and not (
            self.kind == "stand" and self.qualified)

    @property
    def label(self) -> str:
        """Short: "misread INC 0.1°", "slip 0.2°, offsets 0.5°/0.1°", …"""
        axis = {"azimuth": "AZ", "inclination": "INC", "toolface": "TF"}.get(self.axis, "")
        if self.kind == "stand":
            g = self.geometry
            what = (f"INC axis tilt {g.inclination_axis_tilt_deg:g}°"
                    if g.inclination_axis_tilt_deg else
                    f"TF axis tilt {g.toolface_axis_tilt_deg:g}°"
                    if g.toolface_axis_tilt_deg else
                    f"{axis} encoder {max(g.encoder_scale_ppm, key=abs) / 1e4:g} %")
            return f"stand {what}, {'qualified' if self.qualified else 'unqualified'}"
        text = {
            "clean": "clean",
            "misread": f"misread {axis} {self.size:g}°",
            "slip": f"slip {self.size:g}°",
            "disturbance": f"disturbance {self.size:g} µT",
            "dip": f"dip given {self.size:+g}° off",
            "field": f"field given {100 * self.size:+g} %",
            "vibration": f"vibration {self.size:g}× the error",
            "stuck": f"stuck {self.axis}",
            "clipped": f"clipped {self.axis}",
            "noisy": f"noisy {self.axis} {self.size:g}×",
            "temperature": f"warming {self.size:g} °C",
            "seat": f"magnetised seat {self.size:g} µT",
        }[self.kind]
        if any(self.offsets_deg):
            text += " +offsets"
        return text


@dataclass(frozen=True, eq=False)
class FaultyCapture:
    asked_deg: NDArray[np.float64]  # the poses of the set
    readback_deg: NDArray[np.float64]  # what the stand reported
    acc: NDArray[np.float64]
    mag: NDArray[np.float64]
    offsets_deg: tuple[float, float]  # the stand's azimuth and inclination zero
    where: int | None  # the faulty pose, or the first pose after a turn in the seat
    turn: NDArray[np.float64]  # (3, 3) the turn in the seat of the poses from ``where`` on
    geometry: StandGeometry = IDEAL  # the stand's true geometry
    seat_field_ut: NDArray[np.float64] | None = None  # seat: the field fixed to the seat
    # sampled kinds: each pose's sample std (n, 3), standard error of its mean (n, 3) and
    # the probe's temperature (n,)
    acc_std: NDArray[np.float64] | None = None
    mag_std: NDArray[np.float64] | None = None
    acc_se: NDArray[np.float64] | None = None
    mag_se: NDArray[np.float64] | None = None
    temperature_c: NDArray[np.float64] | None = None


def sampled_readings(
    truth: ProbeTruth,
    rotations: NDArray,
    settings: BenchSettings,
    fault: Fault,
    temperature_c: NDArray,
    rng: np.random.Generator,
) -> tuple[NDArray, ...]:
    """Each pose's samples at true attitudes (n, 3, 3), with the fault of the probe's own
    noise, rounded to counts as the probe sends them; returns each sensor's means, sample
    std and standard error of the mean (std/√(effective samples), calib.noise)."""
    m = settings.samples_per_pose
    field_world = frames.reference_field(settings.dip_deg, settings.total_field_ut)
    g = rotations[:, 2, :]
    b = np.einsum("nji,j->ni", rotations, field_world)
    acc, mag = truth.raw(g, b)
    base = np.hstack([acc, mag])
    n = len(base)
    if fault.kind == "temperature":
        warm = (temperature_c - temperature_c[0])[:, None]
        direction = rng.uniform(-1.0, 1.0, (2, 3))
        base[:, :3] += warm * direction[0] * DRIFT_MG_PER_C * 1e-3 * truth.acc_counts_per_g
        base[:, 3:] += warm * direction[1] * DRIFT_UT_PER_C * truth.mag_counts_per_ut
    sigma = np.repeat([settings.acc_sigma_counts, settings.mag_sigma_counts], 3) * np.sqrt(m)
    k = CHANNELS.index(fault.axis) if fault.kind in ("stuck", "clipped", "noisy") else None
    if fault.kind == "noisy":
        sigma[k] *= fault.size
    x = base[:, None, :] + rng.normal(size=(n, m, 6)) * sigma
    if fault.kind == "vibration":
        phi = float(np.exp(-1.0 / VIBRATION_CORRELATION_SAMPLES))
        f = ar1_variance_factor(phi, m)
        # pose means scatter size× σ/√m: σ_v²·f + σ² = size²·σ²
        sv = sigma[:3] * np.sqrt((fault.size**2 - 1.0) / f)
        e = rng.normal(size=(n, m, 3))
        v = np.empty_like(e)
        v[:, 0] = e[:, 0]
        for j in range(1, m):
            v[:, j] = phi * v[:, j - 1] + np.sqrt(1.0 - phi**2) * e[:, j]
        x[:, :, :3] += v * sv
    x = np.rint(x)
    if fault.kind == "stuck":
        x[:, :, k] = np.rint(base[0, k])
    elif fault.kind == "clipped":
        x[:, :, k] = np.minimum(x[:, :, k], np.rint(np.percentile(base[:, k], 75)))
    mean, std = x.mean(axis=1), x.std(axis=1, ddof=1)
    se = np.empty_like(std)

    for cols in (slice(0, 3), slice(3, 6)):
        f = np.array([variance_factor(x[i, :, cols]) for i in range(n)])
        effective = pooled_effective_samples(np.clip(m * (m - f) / ((m - 1) * f), 1.0, m), m)
        se[:, cols] = mean_standard_error(std[:, cols], m, effective[:, None])
    return mean[:, :3], mean[:, 3:], std[:, :3], std[:, 3:], se[:, :3], se[:, 3:]


def readings(
    truth: ProbeTruth,
    rotations: NDArray,
    settings: BenchSettings,
    disturbance_ut: NDArray,
    rng: np.random.Generator,
) -> tuple[NDArray, NDArray]:
    """Mean raw readings at true attitudes (n, 3, 3), with a world-frame field disturbance
    per pose, and the bench's noise on each mean."""
    field_world = frames.reference_field(settings.dip_deg, settings.total_field_ut)
    g = rotations[:, 2, :]
    b = np.einsum("nji,nj->ni", rotations, field_world + disturbance_ut)
    acc, mag = truth.raw(g, b)
    acc = acc + rng.normal(0.0, settings.acc_sigma_counts, acc.shape)
    mag = mag + rng.normal(0.0, settings.mag_sigma_counts, mag.shape)
    return acc, mag


def _attitudes(
    asked: NDArray,
    offsets: tuple[float, float],
    settings: BenchSettings,
    rng: np.random.Generator,
    geometry: StandGeometry = IDEAL,
) -> NDArray:
    moved = np.array(asked, float)
    if settings.stand_repeatability_deg:
        moved = moved + rng.normal(0.0, settings.stand_repeatability_deg, moved.shape)
    return stand_rotation(moved, geometry, *offsets)


def faulty_capture(
    truth: ProbeTruth,
    poses_deg: NDArray,
    fault: Fault,
    settings: BenchSettings,
    rng: np.random.Generator,
) -> FaultyCapture:
    """The captures of ``poses_deg`` with ``fault`` (and the stand's offsets and
    repeatability)."""
    n = len(poses_deg)
    asked = np.array(poses_deg, float)
    readback = asked.copy()
    disturbance = np.zeros((n, 3))
    turn = np.eye(3)
    where = None
    if fault.kind in ("misread", "disturbance"):
        where = int(rng.integers(n))
    if fault.kind == "misread":
        readback[where, AXES.index(fault.axis)] += fault.size * rng.choice([-1.0, 1.0])
    elif fault.kind == "disturbance":
        disturbance[where] = fault.size * _unit(rng)
    elif fault.kind == "slip":
        where = int(rng.integers(n // 4, 3 * n // 4 + 1))
        turn = rotvec_matrix(np.radians(fault.size) * _unit(rng))
    rotations = _attitudes(asked, fault.offsets_deg, settings, rng, fault.geometry)
    if fault.kind == "slip":
        rotations[where:] = rotations[where:] @ turn
    seat = None
    if fault.kind == "seat":  # fixed to the seat: the same field in the probe's frame
        seat = fault.size * _unit(rng)
        disturbance = rotations @ seat
    if fault.kind in SAMPLED:
        temps = 25.0 + (fault.size if fault.kind == "temperature" else 0.0) * np.linspace(
            0.0, 1.0, n)
        acc, mag, acc_std, mag_std, acc_se, mag_se = sampled_readings(
            truth, rotations, settings, fault, temps, rng)
        return FaultyCapture(asked, readback, acc, mag, fault.offsets_deg, where, turn,
                             fault.geometry, acc_std=acc_std, mag_std=mag_std, acc_se=acc_se,
                             mag_se=mag_se, temperature_c=temps)
    acc, mag = readings(truth, rotations, settings, disturbance, rng)
    return FaultyCapture(
        asked, readback, acc, mag, fault.offsets_deg, where, turn, fault.geometry, seat
    )


def _unit(rng: np.random.Generator) -> NDArray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def recapture(
    truth: ProbeTruth,
    cap: FaultyCapture,
    rows: Sequence[int],
    settings: BenchSettings,
    rng: np.random.Generator,
    fault: Fault = Fault(),
) -> FaultyCapture:
    """The named rows captured again: a one-off fault is gone (the stand reads back
    right, the disturbance has passed), a turn in the seat stays, so does a fault of the
    probe's own noise (``fault``)."""
    rows = np.asarray(rows, int)
    r = _attitudes(cap.asked_deg[rows], cap.offsets_deg, settings, rng, cap.geometry)
    if cap.where is not None:
        after = rows >= cap.where
        r[after] = r[after] @ cap.turn
    if cap.acc_std is not None and cap.temperature_c is not None:
        got = sampled_readings(truth, r, settings, fault, cap.temperature_c[rows], rng)
        arrays = [a.copy() for a in (cap.acc, cap.mag, cap.acc_std, cap.mag_std, cap.acc_se,
                                     cap.mag_se)]
        for a, new in zip(arrays, got, strict=True):
            a[rows] = new
        readback = cap.readback_deg.copy()
        readback[rows] = cap.asked_deg[rows]
        return replace(cap, readback_deg=readback, acc=arrays[0], mag=arrays[1],
                       acc_std=arrays[2], mag_std=arrays[3], acc_se=arrays[4],
                       mag_se=arrays[5])
    seat = np.zeros((len(rows), 3)) if cap.seat_field_ut is None else r @ cap.seat_field_ut
    acc, mag = readings(truth, r, settings, seat, rng)
    readback, new_acc, new_mag = cap.readback_deg.copy(), cap.acc.copy(), cap.mag.copy()
    readback[rows] = cap.asked_deg[rows]
    new_acc[rows], new_mag[rows] = acc, mag
    return replace(cap, readback_deg=readback, acc=new_acc, mag=new_mag)


# ---------------------------------------------------------------- the campaign


def default_faults() -> tuple[Fault, ...]:
    """The campaign of ``rig calib bench --faults``: every kind at sizes around the
    thresholds that matter (a misread or a slip of 0.1° must never pass silently)."""
    offsets = (0.5, 0.1)
    return (
        Fault("clean"),
        Fault("clean", offsets_deg=offsets),
        *(Fault("misread", s, "inclination") for s in (0.05, 0.1, 0.3, 1.0)),
        *(Fault("misread", s, "azimuth") for s in (0.1, 0.3, 1.0)),
        *(Fault("misread", s, "toolface") for s in (0.1, 0.3)),
        *(Fault("slip", s) for s in (0.05, 0.1, 0.2, 0.5)),
        Fault("slip", 0.2, offsets_deg=offsets),
        *(Fault("disturbance", s) for s in (0.2, 0.5, 2.0)),
        Fault("dip", 0.3),
        Fault("field", -0.35),
        *stand_faults(),
        *(Fault("seat", s) for s in (0.3, 1.0)),
        *noise_faults(),
    )


def noise_faults() -> tuple[Fault, ...]:
    """The probe's own noise: vibration, a stuck, clipped or noisy axis, warming."""
    return (
        Fault("vibration", 3.0),
        Fault("stuck", axis="mag_y"),
        Fault("stuck", axis="acc_z"),
        Fault("clipped", axis="mag_x"),
        Fault("noisy", 10.0, axis="mag_z"),
        Fault("noisy", 10.0, axis="acc_x"),
        Fault("temperature", 5.0),
    )


def stand_faults() -> tuple[Fault, ...]:
    """The stand's geometry off, on a qualified station and on one without."""
    geometries = (
        *(StandGeometry(inclination_axis_tilt_deg=t) for t in (0.05, 0.2)),
        *(StandGeometry(toolface_axis_tilt_deg=t) for t in (0.05, 0.2)),
        *(StandGeometry(encoder_scale_ppm=tuple(500.0 * (a == k) for a in range(3)))
          for k in range(3)),
    )
    axes = ("", "", "", "", *AXES)
    return tuple(
        Fault("stand", axis=axis, geometry=g, qualified=q)
        for q in (True, False) for g, axis in zip(geometries, axes, strict=True)
    )


def qualified_geometry(true: StandGeometry, rng: np.random.Generator) -> KnownGeometry:
    """What a qualification measured of the stand: the truth within its standard errors."""
    tilt_inc, tilt_tf, scale = QUALIFICATION_SE
    se = StandGeometry(tilt_inc, tilt_tf, scale).vector()  # type: ignore[arg-type]
    measured = true.vector() + rng.normal(0.0, se)
    return KnownGeometry(StandGeometry.of_vector(measured), np.diag(se**2), True)


@dataclass
class CaseResult:
    fault: Fault
    probes: int = 0
    refused_first: int = 0  # the first fit refused the captures
    named_first: int = 0  # … naming the faulty pose, the turn or the field
    refused: int = 0  # still refused after the recaptures
    healed: int = 0  # refused at first, accepted after recapturing the named poses
    accepted: int = 0
    accepted_bad: int = 0  # accepted with coefficients outside the accuracy targets
    max_inc_deg: float = 0.0  # of the accepted probes, on the validation grid
    max_az_deg: float = 0.0
    az_sum_sq: float = 0.0
    inc_sum_sq: float = 0.0
    points_az: int = 0
    points_inc: int = 0
    crb_var_az: list[float] = field(default_factory=list)
    crb_var_inc: list[float] = field(default_factory=list)
    reasons: dict[str, int] = field(default_factory=dict)
    causes: dict[str, int] = field(default_factory=dict)  # of the first refusals
    cause_right: int = 0  # first refusals naming the expected cause
    no_poses: int = 0  # refusals (any round) that name no pose, the field's aside
    examples: list[str] = field(default_factory=list)
    bad_examples: list[dict[str, Any]] = field(default_factory=list)  # what was accepted

    def to_dict(self) -> dict[str, Any]:
        n = max(self.probes, 1)
        faulty = self.fault.faulty
        rms_az = np.sqrt(self.az_sum_sq / self.points_az) if self.points_az else None
        rms_inc = np.sqrt(self.inc_sum_sq / self.points_inc) if self.points_inc else None
        crb_az = float(np.sqrt(np.mean(self.crb_var_az))) if self.crb_var_az else None
        crb_inc = float(np.sqrt(np.mean(self.crb_var_inc))) if self.crb_var_inc else None
        return {
            "fault": self.fault.label,
            "kind": self.fault.kind,
            "size": self.fault.size,
            "axis": self.fault.axis,
            "stand_offsets_deg": list(self.fault.offsets_deg),
            "probes": self.probes,
            "detection_rate": self.refused_first / n if faulty else None,
            "named_rate": self.named_first / n if faulty else None,
            "false_refusal_rate_first_fit": None if faulty else self.refused_first / n,
            "refusal_rate_after_recapture": self.refused / n,
            "healed_rate": self.healed / n,
            "silently_bad_rate": self.accepted_bad / n,
            "silently_bad": self.accepted_bad,
            "accepted": self.accepted,
            INC.max_key: self.max_inc_deg if self.accepted else None,
            AZ.max_key: self.max_az_deg if self.accepted else None,
            INC.rms_key: rms_inc,
            AZ.rms_key: rms_az,
            "crb_rms_inc_deg": crb_inc,
            "crb_rms_az_deg": crb_az,
            "inc_rms_over_crb": None if not (crb_inc and rms_inc) else rms_inc / crb_inc,
            "az_rms_over_crb": None if not (crb_az and rms_az) else rms_az / crb_az,
            "refusals": dict(self.reasons),
            "causes": dict(self.causes),
            "cause_right": self.cause_right,
            "cause_right_rate": (self.cause_right / self.refused_first
                                 if self.refused_first and faulty else None),
            "refusals_naming_no_pose": self.no_poses,
            "examples": list(self.examples),
            "bad_examples": list(self.bad_examples),
        }


def _named(fault: Fault, cap: FaultyCapture, exc: CalibrationError, ids: Sequence[str]) -> bool:
    if fault.kind in ("misread", "disturbance"):
        return isinstance(exc, InconsistentPoseError) and any(
            f.row == cap.where for f in exc.findings
        )
    if fault.kind == "slip":
        change = (exc.details.get("consistency") or {}).get("change_point")
        return isinstance(exc, ProbeMovedError) and change is not None and abs(
            ids.index(change["after"]) - int(cap.where)  # type: ignore[arg-type]
        ) <= 1
    if fault.kind == "stand":
        return isinstance(exc, StandGeometryError)
    if fault.kind in SAMPLED:
        return exc.cause == EXPECTED_CAUSE[fault.kind]
    return fault.kind in ("dip", "field") and isinstance(exc, FieldMismatchError)


def _noise_options(cap: FaultyCapture) -> dict[str, Any]:
    """What the fit is told of sampled captures: their standard errors, sample std and
    temperatures, as from a captures file."""
    return {
        "acc_sigma_counts": cap.acc_se, "mag_sigma_counts": cap.mag_se,
        "acc_std_counts": cap.acc_std, "mag_std_counts": cap.mag_std,
        "temperature_c": cap.temperature_c,
    }


def run_case(
    poses_deg: NDArray,
    fault: Fault,
    probes: int,
    settings: BenchSettings,
    rng: np.random.Generator,
    recaptures: int = 2,
    crb: bool = False,
    progress: Callable[[], None] | None = None,
) -> CaseResult:
    """``probes`` simulated probes with one fault, fitted and healed as the EOL does."""
    poses = np.asarray(poses_deg, float)
    n = len(poses)
    ids = [f"P{i + 1:02d}" for i in range(n)]
    grid = validation_grid()
    keep = np.abs(grid[:, 1]) <= settings.azimuth_max_inclination_deg
    options = fit_options(settings, n)
    if fault.kind == "field":
        options["total_field_ut"] = settings.total_field_ut * (1.0 + fault.size)
    dip_ref = settings.dip_deg + (fault.size if fault.kind == "dip" else 0.0)
    out = CaseResult(fault)
    base_options = dict(options)
    for _ in range(probes):
        truth = draw_probe_truth(rng)
        if fault.kind == "stand" and fault.qualified:
            options["stand"] = qualified_geometry(fault.geometry, rng)
        cap = faulty_capture(truth, poses, fault, settings, rng)
        coefficients = None
        first: CalibrationError | None = None
        last: CalibrationError | None = None
        for round_ in range(recaptures + 1):
            if cap.acc_se is not None:
                options = base_options | _noise_options(cap) | (
                    {"stand": options["stand"]} if "stand" in options else {})
            try:
                coefficients = fit(
                    cap.readback_deg, cap.acc, cap.mag, dip_deg=dip_ref, pose_ids=ids, **options
                )
                break
            except CalibrationError as exc:
                first = exc if first is None else first
                last = exc
                out.no_poses += not exc.poses and not isinstance(exc, FieldMismatchError)
                if not isinstance(exc, InconsistentPoseError) or round_ == recaptures:
                    break
                cap = recapture(truth, cap, [f.row for f in exc.findings], settings, rng, fault)
        out.probes += 1
        if first is not None:
            out.refused_first += 1
            out.named_first += _named(fault, cap, first, ids)
            cause = first.cause or type(first).__name__
            out.causes[cause] = out.causes.get(cause, 0) + 1
            expected = EXPECTED_CAUSE.get(fault.kind)
            out.cause_right += (first.cause == expected if expected is not None
                                else isinstance(first, FieldMismatchError))
        if coefficients is None:
            out.refused += 1
            name = type(last).__name__
            out.reasons[name] = out.reasons.get(name, 0) + 1
            if len(out.examples) < 3:
                out.examples.append(str(last))
        else:
            out.accepted += 1
            out.healed += first is not None
            e = truth_errors(coefficients, truth, grid, settings.dip_deg, settings.total_field_ut)
            inc, az = np.abs(e.inc_err_deg), np.abs(e.az_err_deg[keep])
            out.max_inc_deg = max(out.max_inc_deg, float(inc.max()))
            out.max_az_deg = max(out.max_az_deg, float(az.max()))
            out.inc_sum_sq += float(np.sum(inc**2))
            out.az_sum_sq += float(np.sum(az**2))
            out.points_inc += len(inc)
            out.points_az += len(az)
            bad = bool(inc.max() > BAD_INC_DEG or az.max() > BAD_AZ_DEG)
            out.accepted_bad += bad
            if bad and len(out.bad_examples) < 5:
                out.bad_examples.append(
                    {
                        INC.max_key: float(inc.max()),
                        AZ.max_key: float(az.max()),
                        "faulty_row": cap.where,
                        "first_refusal": None if first is None else str(first),
                        "chi2": coefficients.fit["consistency"]["chi2"],
                    }
                )
            if crb:
                vi, vz = cramer_rao(truth, poses, grid, settings)
                out.crb_var_inc.append(float(np.mean(vi)))
                out.crb_var_az.append(float(np.mean(vz[keep])))
        if progress is not None:
            progress()
    return out


def run_campaign(
    poses_deg: NDArray,
    faults: Sequence[Fault] = (),
    settings: BenchSettings | None = None,
    clean_probes: int = 1000,
    fault_probes: int = 200,
    recaptures: int = 2,
    progress: Callable[[int, int], None] | None = None,
) -> list[CaseResult]:
    """Every case of ``faults`` (default: ``default_faults()``); clean cases with
    ``clean_probes`` probes and their Cramér–Rao bound, the others ``fault_probes``."""
    settings = settings or BenchSettings(stand_repeatability_deg=0.003)
    faults = tuple(faults) or default_faults()
    rng = np.random.default_rng(settings.seed)
    sizes = [fault_probes if f.faulty else clean_probes for f in faults]
    total, done = sum(sizes), 0

    def tick() -> None:
        nonlocal done
        done += 1
        if progress is not None:
            progress(done, total)

    return [
        run_case(poses_deg, f, n, settings, rng, recaptures, crb=not f.faulty, progress=tick)
        for f, n in zip(faults, sizes, strict=True)
    ]
