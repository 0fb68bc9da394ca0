"""Faults a line meets, simulated on synthetic captures with their truth hidden in the
capture (the campaign that measures how the calibrator handles them is
calib.fault_campaign, ``rig calib bench --faults``).

Fault kinds (``Fault``):

- ``misread``: the stand reads one pose back wrong by ``size`` degrees on one axis (the
  probe was where it should be);
- ``slip``: the probe turns ``size`` degrees in its seat (about a random axis) before the
  k-th pose, k drawn from the middle half of the tour, and stays turned;
- ``disturbance``: a magnetic disturbance of ``size`` µT (random direction) at ``poses``
  poses, gone when they are captured again;
- ``dip`` / ``field``: the station's reference dip given ``size`` degrees wrong, or its
  total field wrong by the fraction ``size``;
- ``stand``: the stand's geometry off (calib.stand: an axis not perpendicular to the one
  before it, an encoder's scale): on a station whose qualification measured it
  (``qualified``: the fit holds the geometry, measured with a qualification's standard
  errors, ``QUALIFICATION_SE``) or on one without (the fit holds the ideal stand);
- ``seat``: a magnetised seat, a field of ``size`` µT fixed in the probe's frame at every
  pose: no EOL can tell it from the probe's own bias (only the qualification can, ``rig
  qualify``), so what it passes is silently bad;
- magnetic fields that are not the site's: ``tool`` — a magnetised tool on the bench, a
  dipole ``TOOL_DISTANCE_M`` from the stand's centre whose field there is ``size`` µT,
  seen by a magnetometer ``SENSOR_OFFSET_M`` along the probe from the centre (so its field
  changes as the stand turns the probe); ``fixture`` — a steel part on the cradle, ``size``
  µT across the tool axis fixed in the frame the toolface axis turns in (it turns with
  azimuth and inclination, not with toolface); ``jump`` — the probe's magnetisation jumps
  by ``size`` µT (its magnetometer bias) before the k-th pose and stays;
- ``nonlinear``: the accelerometer's axes are nonlinear, each output off by a quadratic
  term whose largest deviation from a straight line over the full scale is ``size`` of
  the full scale (each axis 0.5 … 1 of it, random sign);
- the probe's own noise, simulated sample by sample (``BenchSettings.samples_per_pose``,
  each pose's mean, sample std and standard error as the station computes them,
  calib.noise): ``vibration`` — the accelerometer's pose means scatter ``size`` times
  their independent-sample error (time-correlated noise, an AR(1) of correlation
  ``VIBRATION_CORRELATION_SAMPLES``), which the probe should pass; ``slow`` — noise slower
  than a window (a stand that sways, 1/f noise): every pose's means off by ``size`` times
  a calibration window's standard error, constant within the window (invisible in its
  samples), so the probe should pass; ``stuck`` — the ``axis`` (``acc_x`` … ``mag_z``)
  reads one value at every pose, or with ``poses`` > 0 holds its last reading over that
  many poses in a row (then works again); ``clipped`` — it is clipped at a rail a quarter
  of the poses are beyond; ``noisy`` — it is ``size`` times as noisy; ``temperature`` —
  the probe warms by ``size`` °C over the tour, its biases drifting (``drift_mg_per_c``,
  ``drift_nt_per_c`` per axis, random directions);
- ``clean``: none; any of them on a stand whose zero offsets are ``offsets_deg``.

A fault with ``windows`` (and every kind of the probe's own noise or of a field) is
captured sample by sample, with the std columns a station writes; the others as noisy
means the fit is told the noise of. A capture's truth (``FaultState``) is drawn once per
probe and stays for its recaptures: a one-off fault (a misread, a disturbance, a stuck
window, slow noise) is gone when a pose is captured again, a turn in the seat, a tool on
the bench, a fixture, a jump of the magnetisation and a nonlinear sensor stay.
"""

from __future__ import annotations

import typing
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from calib import frames
from calib.bench import BenchSettings
from calib.frames import rotvec_matrix
from calib.noise import (
    ar1_variance_factor,
    mean_standard_error,
    pooled_effective_samples,
    variance_factor,
)
from calib.stand import IDEAL, StandGeometry
from calib.stand import rotation as stand_rotation
from calib.synthetic import FULL_SCALE_COUNTS, ProbeTruth

AXES = ("azimuth", "inclination", "toolface")
Kind = Literal[
    "clean", "misread", "slip", "disturbance", "dip", "field", "stand", "seat",
    "vibration", "slow", "stuck", "clipped", "noisy", "temperature",
    "tool", "fixture", "jump", "nonlinear",
]
KINDS: tuple[str, ...] = typing.get_args(Kind)
SAMPLED = ("vibration", "slow", "stuck", "clipped", "noisy", "temperature", "tool",
           "fixture", "jump", "nonlinear")
CHANNELS = ("acc_x", "acc_y", "acc_z", "mag_x", "mag_y", "mag_z")
VIBRATION_CORRELATION_SAMPLES = 5.0  # e^(-1/5) from one sample to the next
DRIFT_MG_PER_C = 0.2  # the temperature fault's bias drift, per axis
DRIFT_NT_PER_C = 20.0
TOOL_DISTANCE_M = 0.5  # a tool on the bench, from the stand's centre (and 0.2 m below it)
SENSOR_OFFSET_M = 0.15  # the magnetometer, along the probe from the stand's centre


@dataclass(frozen=True)
class Fault:
    kind: Kind = "clean"
    size: float = 0.0  # degrees (misread, slip, dip), µT (disturbance, …), fraction (field)
    axis: str = ""  # misread: azimuth, inclination or toolface; stuck …: acc_x … mag_z
    offsets_deg: tuple[float, float] = (0.0, 0.0)  # the stand's azimuth and inclination zero
    geometry: StandGeometry = IDEAL  # stand: the stand's true geometry
    qualified: bool = False  # stand: the fit holds the geometry a qualification measured
    poses: int = 0  # disturbance: at this many poses (0: one); stuck: for this many (0: all)
    windows: bool = False  # captured sample by sample, with std columns (the SAMPLED always)
    drift_mg_per_c: float = DRIFT_MG_PER_C  # temperature: the biases' drift, per axis
    drift_nt_per_c: float = DRIFT_NT_PER_C

    @property
    def faulty(self) -> bool:
        """A fault the fit should refuse (a qualified stand's probes are good ones, so are
        those of a vibrating stand: their noise is what the captures say, or more)."""
        return self.kind not in ("clean", "vibration", "slow") and not (
            self.kind == "stand" and self.qualified)

    @property
    def sampled(self) -> bool:
        return self.windows or self.kind in SAMPLED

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
        where = f" at {self.poses} poses" if self.poses > 1 else ""
        text = {
            "clean": "clean",
            "misread": f"misread {axis} {self.size:g}°",
            "slip": f"slip {self.size:g}°",
            "disturbance": f"disturbance {self.size:g} µT{where}",
            "dip": f"dip given {self.size:+g}° off",
            "field": f"field given {100 * self.size:+g} %",
            "vibration": f"vibration {self.size:g}× the error",
            "slow": f"slow vibration {self.size:g}× the error",
            "stuck": f"stuck {self.axis}" + (f" for {self.poses} poses" if self.poses else ""),
            "clipped": f"clipped {self.axis}",
            "noisy": f"noisy {self.axis} {self.size:g}×",
            "temperature": f"warming {self.size:g} °C"
            + ("" if self.drift_mg_per_c == DRIFT_MG_PER_C
               else f" ({self.drift_mg_per_c:g} mg/°C)"),
            "seat": f"magnetised seat {self.size:g} µT",
            "tool": f"magnetised tool on the bench {1000 * self.size:g} nT",
            "fixture": f"steel fixture on the cradle {1000 * self.size:g} nT",
            "jump": f"magnetisation jump {1000 * self.size:g} nT",
            "nonlinear": f"accelerometer nonlinearity {100 * self.size:g} % FS",
        }[self.kind]
        if any(self.offsets_deg):
            text += " +offsets"
        return text


@dataclass(frozen=True, eq=False)
class FaultState:
    """A probe's fault as drawn: what the captures and their recaptures hold."""

    where: int | None = None  # the faulty pose, the first after a turn or a jump, or a stuck run's
    rows: tuple[int, ...] = ()  # disturbance: its poses; stuck: the poses it holds over
    turn: NDArray[np.float64] = field(default_factory=lambda: np.eye(3))
    disturbance_ut: NDArray[np.float64] | None = None  # (n, 3) world frame, one-off
    seat_ut: NDArray[np.float64] | None = None  # (3) the probe's frame
    fixture_ut: NDArray[np.float64] | None = None  # (3) the cradle's frame
    tool: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None  # position m, moment
    jump_counts: NDArray[np.float64] | None = None  # (3) the magnetometer bias' step
    nonlinear: NDArray[np.float64] | None = None  # (3) per accelerometer axis, 1/counts
    drift_counts_per_c: NDArray[np.float64] | None = None  # (6) the readings' bias drift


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
    # sampled captures: each pose's sample std (n, 3), standard error of its mean (n, 3) and
    # the probe's temperature (n,)
    acc_std: NDArray[np.float64] | None = None
    mag_std: NDArray[np.float64] | None = None
    acc_se: NDArray[np.float64] | None = None
    mag_se: NDArray[np.float64] | None = None
    temperature_c: NDArray[np.float64] | None = None
    state: FaultState = field(default_factory=FaultState)


def _unit(rng: np.random.Generator) -> NDArray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def dipole_field_ut(position_m: NDArray, moment: NDArray, at_m: NDArray) -> NDArray:
    """The field (µT, world frame) of a dipole at ``position_m`` at points ``at_m`` (n, 3);
    ``moment`` in µT·m³ (μ₀/4π folded in)."""
    r = np.asarray(at_m, float) - position_m
    d = np.linalg.norm(r, axis=1, keepdims=True)
    u = r / d
    return (3.0 * u * (u @ moment)[:, None] - moment) / d**3


def draw_state(
    fault: Fault, n: int, truth: ProbeTruth, rng: np.random.Generator
) -> FaultState:
    """What this fault is on this probe (``n`` poses): where it strikes, its direction."""
    k = fault.kind
    if k in ("misread", "disturbance"):
        count = max(1, fault.poses) if k == "disturbance" else 1
        rows = ((int(rng.integers(n)),) if count == 1
                else tuple(sorted(int(i) for i in rng.choice(n, size=count, replace=False))))
        disturbance = None
        if k == "disturbance":
            disturbance = np.zeros((n, 3))
            for i in rows:
                disturbance[i] = fault.size * _unit(rng)
        return FaultState(where=rows[0], rows=rows, disturbance_ut=disturbance)
    if k == "slip":
        where = int(rng.integers(n // 4, 3 * n // 4 + 1))
        turn = rotvec_matrix(np.radians(fault.size) * _unit(rng))
        return FaultState(where=where, turn=turn)
    if k == "jump":
        where = int(rng.integers(n // 4, 3 * n // 4 + 1))
        return FaultState(where=where, jump_counts=fault.size * truth.mag_counts_per_ut
                          * _unit(rng))
    if k == "seat":
        return FaultState(seat_ut=fault.size * _unit(rng))
    if k == "fixture":
        phi = rng.uniform(0.0, 2.0 * np.pi)
        return FaultState(fixture_ut=fault.size * np.array([0.0, np.cos(phi), np.sin(phi)]))
    if k == "tool":
        heading = rng.uniform(0.0, 2.0 * np.pi)
        position = np.array([TOOL_DISTANCE_M * np.cos(heading),
                             TOOL_DISTANCE_M * np.sin(heading), 0.2])
        moment = _unit(rng)
        scale = fault.size / np.linalg.norm(dipole_field_ut(position, moment, np.zeros((1, 3))))
        return FaultState(tool=(position, moment * scale))
    if k == "nonlinear":
        shares = rng.uniform(0.5, 1.0, 3) * rng.choice([-1.0, 1.0], 3)
        # x² deviates from its best line over ±1 by up to 1/2: q·FS²/2 = size·FS
        return FaultState(nonlinear=shares * 2.0 * fault.size / FULL_SCALE_COUNTS)
    if k == "temperature":
        direction = rng.uniform(-1.0, 1.0, (2, 3))
        rates = np.concatenate([
            direction[0] * fault.drift_mg_per_c * 1e-3 * truth.acc_counts_per_g,
            direction[1] * fault.drift_nt_per_c * 1e-3 * truth.mag_counts_per_ut,
        ])
        return FaultState(drift_counts_per_c=rates)
    if k == "stuck" and fault.poses:
        start = int(rng.integers(1, n - fault.poses + 1))
        return FaultState(where=start, rows=tuple(range(start, start + fault.poses)))
    return FaultState()


def _moves(
    asked: NDArray,
    offsets: tuple[float, float],
    settings: BenchSettings,
    rng: np.random.Generator,
    geometry: StandGeometry = IDEAL,
) -> tuple[NDArray, NDArray]:
    """The stand's true angles of each move (its repeatability about the asked) and the
    attitudes they give."""
    moved = np.array(asked, float)
    if settings.stand_repeatability_deg:
        moved = moved + rng.normal(0.0, settings.stand_repeatability_deg, moved.shape)
    return moved, stand_rotation(moved, geometry, *offsets)


def _turned(rotations: NDArray, rows: NDArray, state: FaultState) -> NDArray:
    """The probe's attitudes with its turn in the seat from ``state.where`` on (``rows``: the
    tour positions of ``rotations``; ``None`` positions are recaptures, after the tour)."""
    if state.where is None or np.allclose(state.turn, np.eye(3)):
        return rotations
    out = rotations.copy()
    after = rows >= state.where
    out[after] = out[after] @ state.turn
    return out


def ideal_readings(
    truth: ProbeTruth,
    rotations: NDArray,
    settings: BenchSettings,
    state: FaultState,
    rows: NDArray,
    recaptured: bool,
    toolface_deg: NDArray | None = None,
) -> NDArray:
    """Noise-free raw readings (n, 6) of the probe at its true attitudes (n, 3, 3), with the
    fields and the sensor faults of ``state`` at the tour positions ``rows`` (a one-off
    field is gone when ``recaptured``); ``toolface_deg``: the stand's true toolface angle
    of each move (where a fixture on the cradle is turned from)."""
    field_world = np.broadcast_to(
        frames.reference_field(settings.dip_deg, settings.total_field_ut), (len(rows), 3)
    ).copy()
    if state.disturbance_ut is not None and not recaptured:
        field_world += state.disturbance_ut[rows]
    if state.tool is not None:
        sensor = rotations[:, :, 0] * SENSOR_OFFSET_M  # the probe's x axis in the world
        field_world += dipole_field_ut(*state.tool, sensor)
    b = np.einsum("nji,nj->ni", rotations, field_world)
    if state.seat_ut is not None:
        b = b + state.seat_ut
    if state.fixture_ut is not None and toolface_deg is not None:
        # the cradle's frame is the probe's turned back by the toolface axis: Rx(T)ᵀ·h
        rx = frames.rot_x(np.radians(toolface_deg))
        b = b + np.einsum("nji,j->ni", rx, state.fixture_ut)
    g = rotations[:, 2, :]
    acc, mag = truth.raw(g, b)
    if state.nonlinear is not None:
        bias = np.asarray(truth.accelerometer.bias_counts)
        acc = acc + state.nonlinear * (acc - bias) ** 2
    if state.jump_counts is not None:
        after = np.ones(len(rows), bool) if recaptured else rows >= state.where
        mag = mag + np.where(after[:, None], state.jump_counts, 0.0)
    return np.hstack([acc, mag])


def sampled_readings(
    base: NDArray,
    settings: BenchSettings,
    fault: Fault,
    rng: np.random.Generator,
    samples: int | None = None,
    stuck_rows: Sequence[int] = (),
) -> tuple[NDArray, ...]:
    """Each pose's samples about its noise-free readings ``base`` (n, 6), with the fault of
    the probe's own noise, rounded to counts as the probe sends them; returns each
    sensor's means, sample std and standard error of the mean (std/√(effective samples),
    calib.noise). ``stuck_rows``: the poses (rows of ``base``) a partly stuck axis holds
    its last reading over."""
    m = samples or settings.samples_per_pose
    n = len(base)
    mean_sigma = np.repeat([settings.acc_sigma_counts, settings.mag_sigma_counts], 3)
    sigma = mean_sigma * np.sqrt(settings.samples_per_pose)  # per sample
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
    elif fault.kind == "slow":  # constant within a window: size× a calibration mean's error
        x += rng.normal(size=(n, 1, 6)) * fault.size * mean_sigma
    x = np.rint(x)
    if fault.kind == "stuck" and not fault.poses:
        x[:, :, k] = np.rint(base[0, k])
    elif fault.kind == "stuck":
        for i in stuck_rows:  # holds the last sample it read before
            x[i, :, k] = x[i - 1, -1, k] if i > 0 else np.rint(base[0, k])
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


def tour_temperatures(fault: Fault, n: int) -> NDArray:
    """The probe's temperature at each of ``n`` poses of the tour."""
    rise = fault.size if fault.kind == "temperature" else 0.0
    return 25.0 + rise * np.linspace(0.0, 1.0, n)


def _capture_rows(
    truth: ProbeTruth,
    asked: NDArray,
    rows: NDArray,
    fault: Fault,
    state: FaultState,
    settings: BenchSettings,
    rng: np.random.Generator,
    temperature_c: NDArray,
    recaptured: bool,
    samples: int | None = None,
) -> tuple[NDArray, ...]:
    """The readings of the tour positions ``rows`` (poses ``asked``): means, std and errors
    (sampled), or means alone."""
    moved, r = _moves(asked, fault.offsets_deg, settings, rng, fault.geometry)
    r = _turned(r, rows, state)
    base = ideal_readings(truth, r, settings, state, rows, recaptured, moved[:, 2])
    if state.drift_counts_per_c is not None:
        base = base + (temperature_c - 25.0)[:, None] * state.drift_counts_per_c
    if not fault.sampled:
        acc = base[:, :3] + rng.normal(0.0, settings.acc_sigma_counts, (len(rows), 3))
        return acc, base[:, 3:] + rng.normal(0.0, settings.mag_sigma_counts, (len(rows), 3))
    stuck = () if recaptured else [j for j, i in enumerate(rows) if i in state.rows]
    return sampled_readings(base, settings, fault, rng, samples,
                            stuck if fault.kind == "stuck" else ())


def faulty_capture(
    truth: ProbeTruth,
    poses_deg: NDArray,
    fault: Fault,
    settings: BenchSettings,
    rng: np.random.Generator,
) -> FaultyCapture:
    """The captures of ``poses_deg`` (in capture order) with ``fault`` (and the stand's
    offsets and repeatability)."""
    n = len(poses_deg)
    asked = np.array(poses_deg, float)
    state = draw_state(fault, n, truth, rng)
    readback = asked.copy()
    if fault.kind == "misread":
        readback[state.where, AXES.index(fault.axis)] += fault.size * rng.choice([-1.0, 1.0])
    temps = tour_temperatures(fault, n)
    got = _capture_rows(truth, asked, np.arange(n), fault, state, settings, rng, temps, False)
    where = state.where if fault.kind in ("misread", "disturbance", "slip", "jump") else None
    seat = state.seat_ut
    if not fault.sampled:
        return FaultyCapture(asked, readback, got[0], got[1], fault.offsets_deg, where,
                             state.turn, fault.geometry, seat, state=state)
    acc, mag, acc_std, mag_std, acc_se, mag_se = got
    return FaultyCapture(asked, readback, acc, mag, fault.offsets_deg, where, state.turn,
                         fault.geometry, seat, acc_std=acc_std, mag_std=mag_std,
                         acc_se=acc_se, mag_se=mag_se, temperature_c=temps, state=state)


def recapture(
    truth: ProbeTruth,
    cap: FaultyCapture,
    rows: Sequence[int],
    settings: BenchSettings,
    rng: np.random.Generator,
    fault: Fault = Fault(),
) -> FaultyCapture:
    """The named rows captured again, after the tour: a one-off fault is gone (the stand
    reads back right, the disturbance has passed, a stuck axis works again), a turn in
    the seat, a magnetic tool or fixture, a jump and a sensor's own fault stay."""
    rows = np.asarray(rows, int)
    state = cap.state
    if fault.kind == "seat" and cap.seat_field_ut is not None and state.seat_ut is None:
        state = replace(state, seat_ut=cap.seat_field_ut)
    if cap.where is not None and state.where is None and fault.kind == "slip":
        state = replace(state, where=cap.where, turn=cap.turn)
    temps = (cap.temperature_c[rows] if cap.temperature_c is not None
             else np.full(len(rows), 25.0))
    again = replace(fault, offsets_deg=cap.offsets_deg, geometry=cap.geometry,
                    windows=cap.acc_std is not None)
    got = _capture_rows(truth, cap.asked_deg[rows], rows, again, state, settings, rng, temps,
                        True)
    readback = cap.readback_deg.copy()
    readback[rows] = cap.asked_deg[rows]
    arrays = {"acc": cap.acc, "mag": cap.mag, "acc_std": cap.acc_std, "mag_std": cap.mag_std,
              "acc_se": cap.acc_se, "mag_se": cap.mag_se}
    out = {}
    for (name, old), new in zip(arrays.items(), got, strict=False):
        a = old.copy()
        a[rows] = new
        out[name] = a
    return replace(cap, readback_deg=readback, **out)


def validation_capture(
    truth: ProbeTruth,
    poses_deg: NDArray,
    fault: Fault,
    state: FaultState,
    settings: BenchSettings,
    rng: np.random.Generator,
    temperature_c: NDArray | None = None,
) -> dict[str, NDArray]:
    """Validation captures of ``poses_deg`` (``settings.validation_samples_per_pose`` each)
    with the fault's lasting part and its noise, as verification sees them: the read-back,
    the means and each mean's standard error."""
    n = len(poses_deg)
    asked = np.asarray(poses_deg, float)
    temps = np.full(n, 25.0) if temperature_c is None else np.asarray(temperature_c, float)
    sampled = replace(fault, windows=True) if fault.kind not in ("stuck", "clipped") else \
        Fault(windows=True)
    acc, mag, _, _, acc_se, mag_se = _capture_rows(
        truth, asked, np.full(n, -1), sampled, replace(state, disturbance_ut=None, rows=()),
        settings, rng, temps, True, settings.validation_samples_per_pose,
    )
    return {"poses_deg": asked, "acc": acc, "mag": mag, "acc_se": acc_se, "mag_se": mag_se}
