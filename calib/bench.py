"""Monte Carlo benchmark of the calibration methods, and the Cramér–Rao bound to judge them.

Each simulated probe has errors drawn by ``calib.synthetic.draw_probe_truth`` (biases up
to ±5 % of full scale, scale ±5 %, non-orthogonality ±2°, misalignment ±3°). Its raw
readings at the calibration poses get Gaussian noise on the per-pose means; it is fitted
by each method, with and without noise, and each fit is scored on a dense noise-free
grid of validation poses the fit never saw. The Cramér–Rao bound of the inclination and
azimuth errors at the validation poses follows from the Fisher information of the raw
readings (calib.refine's model and Jacobian) for the pose set and noise: no unbiased
calibration from these captures can do better on average.

Pure: the caller chooses the poses and the random seed, and times what it wants.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib import frames, qc
from calib.errors import CalibrationError
from calib.fit import METHODS, Nominal, Tolerances, fit
from calib.model import ProbeCoefficients
from calib.refine import PoseNoise, RawModel, fisher_information
from calib.synthetic import ACC_COUNTS_PER_G, MAG_COUNTS_PER_UT, ProbeTruth, draw_probe_truth


class NoiseInCounts:
    """The per-pose noise of a benchmark's settings in counts, as the fits take it."""

    acc_noise_g: float  # per-pose mean, 1σ per axis
    mag_noise_fraction: float  # of the total field
    total_field_ut: float

    @property
    def acc_sigma_counts(self) -> float:
        return self.acc_noise_g * ACC_COUNTS_PER_G

    @property
    def mag_sigma_counts(self) -> float:
        return self.mag_noise_fraction * self.total_field_ut * MAG_COUNTS_PER_UT


@dataclass(frozen=True)
class BenchSettings(NoiseInCounts):
    probes: int = 100
    seed: int = 0
    dip_deg: float = 58.0  # the simulated site; the fits estimate the dip
    total_field_ut: float = 52.0  # given to the fits
    acc_noise_g: float = 0.2e-3  # per-pose mean, 1σ per axis
    mag_noise_fraction: float = 2e-4  # of the total field, per-pose mean, 1σ per axis
    azimuth_max_inclination_deg: float = 80.0  # TF and AZ scored up to this |inclination|
    stand_repeatability_deg: float = 0.0  # 1σ per axis and move, simulated and modelled
    samples_per_pose: int = 50  # behind each mean, where samples are simulated (calib.faults)
    validation_samples_per_pose: int = 20  # behind each validation mean (the station's)


def validation_grid() -> NDArray[np.float64]:
    """3312 poses: azimuth and toolface every 30° (offset 15° and 10°), inclination every 8°
    from −88° to 88°, so none coincides with a calibration pose on a round-number grid."""
    return frames.orientation_grid(
        30.0, 8.0, 30.0, max_inclination_deg=88.0, az_offset_deg=15.0, tf_offset_deg=10.0
    )


def random_poses(rng: np.random.Generator, n: int) -> NDArray[np.float64]:
    """Orientations uniform over all rotations (sin I uniform)."""
    return np.column_stack(
        [
            rng.uniform(0.0, 360.0, n),
            np.degrees(np.arcsin(rng.uniform(-1.0, 1.0, n))),
            rng.uniform(0.0, 360.0, n),
        ]
    )


def simulate(
    truth: ProbeTruth,
    poses_deg: ArrayLike,
    dip_deg: float,
    total_field_ut: float,
    acc_sigma_counts: float = 0.0,
    mag_sigma_counts: float = 0.0,
    rng: np.random.Generator | None = None,
) -> tuple[NDArray, NDArray]:
    """Mean raw readings of a probe at poses, with Gaussian noise of the given σ (counts)."""
    p = np.asarray(poses_deg, float)
    acc, mag = truth.raw(
        frames.gravity_vector(*p.T), frames.field_vector(*p.T, dip_deg, total_field_ut)
    )
    if acc_sigma_counts or mag_sigma_counts:
        rng = rng if rng is not None else np.random.default_rng()
        acc = acc + rng.normal(0.0, acc_sigma_counts, acc.shape)
        mag = mag + rng.normal(0.0, mag_sigma_counts, mag.shape)
    return acc, mag


def truth_errors(
    coefficients: ProbeCoefficients,
    truth: ProbeTruth,
    poses_deg: ArrayLike,
    dip_deg: float,
    total_field_ut: float,
    limits: qc.Limits = qc.Limits(),
) -> qc.PoseErrors:
    """The errors of coefficients against a probe's truth at poses (noise-free readings,
    azimuth against magnetic north): what the probe reads once it leaves the stand."""
    p = np.asarray(poses_deg, float)
    acc, mag = simulate(truth, p, dip_deg, total_field_ut)
    return qc.pose_errors(
        coefficients.accelerometer.apply(acc),
        coefficients.magnetometer.apply(mag),
        frames.rotation_matrix(*p.T),
        coefficients.reference.dip_deg,
        total_field_ut,
        limits,
    )


def capture(
    truth: ProbeTruth,
    readback_deg: ArrayLike,
    settings: BenchSettings,
    rng: np.random.Generator,
    azimuth_zero_deg: float = 0.0,
    inclination_zero_deg: float = 0.0,
) -> tuple[NDArray, NDArray, NDArray]:
    """Noisy mean readings of a probe at poses the stand reads back as ``readback_deg``:
    the true poses are off by the stand's zero offsets and its repeatability (each axis,
    each move). Returns acc, mag and the true poses."""
    true = np.asarray(readback_deg, float) + np.array(
        [azimuth_zero_deg, inclination_zero_deg, 0.0]
    )
    if settings.stand_repeatability_deg:
        true = true + rng.normal(0.0, settings.stand_repeatability_deg, true.shape)
    acc, mag = simulate(
        truth, true, settings.dip_deg, settings.total_field_ut,
        settings.acc_sigma_counts, settings.mag_sigma_counts, rng,
    )
    return acc, mag, true


def fit_options(settings: BenchSettings, n: int) -> dict:
    """What the bench tells the fit of n captures: their noise (as std columns would),
    the site's total field, the probe's nominal sensitivities, the stand's repeatability."""
    return {
        "total_field_ut": settings.total_field_ut,
        "acc_sigma_counts": np.full((n, 3), settings.acc_sigma_counts),
        "mag_sigma_counts": np.full((n, 3), settings.mag_sigma_counts),
        "nominal": Nominal(ACC_COUNTS_PER_G, MAG_COUNTS_PER_UT),
        "tolerances": Tolerances(stand_repeatability_deg=settings.stand_repeatability_deg),
    }


def truth_theta(
    truth: ProbeTruth,
    dip_deg: float,
    total_field_ut: float,
    azimuth_zero_deg: float = 0.0,
    inclination_zero_deg: float = 0.0,
) -> NDArray:
    """The joint model's parameters (calib.refine) of a probe on a stand with offsets."""
    c = truth.coefficients(dip_deg, total_field_ut)
    a, m = c.accelerometer, c.magnetometer
    return RawModel.pack(
        a.matrix, a.bias, m.matrix, m.bias, dip_deg, azimuth_zero_deg, inclination_zero_deg
    )


def _angles(theta: NDArray, acc: NDArray, mag: NDArray) -> tuple[NDArray, NDArray]:
    g = (acc - theta[9:12]) @ theta[0:9].reshape(3, 3).T
    b = (mag - theta[21:24]) @ theta[12:21].reshape(3, 3).T
    return frames.inclination_deg(g), frames.azimuth_deg(g, b)


def cramer_rao(
    truth: ProbeTruth,
    poses_deg: ArrayLike,
    validation_deg: ArrayLike,
    settings: BenchSettings,
) -> tuple[NDArray, NDArray]:
    """Lower bounds of the variance (deg²) of the INC and AZ error at each validation pose.

    The Fisher information of the calibration captures (calib.refine.fisher_information)
    about the 24 coefficients, the dip and the stand's two zero offsets (all estimated, as
    the fits do), inverted and projected onto the gradient of each validation angle.
    """
    p = np.asarray(poses_deg, float)
    theta = truth_theta(truth, settings.dip_deg, settings.total_field_ut)
    noise = PoseNoise.of(
        len(p), settings.acc_sigma_counts, settings.mag_sigma_counts,
        settings.stand_repeatability_deg,
    )
    info = fisher_information(p, theta, settings.total_field_ut, noise)
    scale = 1.0 / np.sqrt(np.diag(info))
    cov = np.linalg.inv(info * scale[:, None] * scale[None, :]) * scale[:, None] * scale[None, :]

    v = np.asarray(validation_deg, float)
    acc, mag = simulate(truth, v, settings.dip_deg, settings.total_field_ut)
    grads_inc = np.zeros((len(v), len(theta)))
    grads_az = np.zeros_like(grads_inc)
    steps = np.full(len(theta), 1e-3)  # biases, counts
    steps[0:9] = 1e-6 * np.linalg.norm(theta[0:9])
    steps[12:21] = 1e-6 * np.linalg.norm(theta[12:21])
    steps[24:] = 1e-6  # dip and the stand's offsets, rad: the coefficients do not see them
    for j, h in enumerate(steps):
        up, down = theta.copy(), theta.copy()
        up[j] += h
        down[j] -= h
        inc_u, az_u = _angles(up, acc, mag)
        inc_d, az_d = _angles(down, acc, mag)
        grads_inc[:, j] = (inc_u - inc_d) / (2 * h)
        grads_az[:, j] = frames.wrap_deg(az_u - az_d) / (2 * h)
    var_inc = np.einsum("pi,ij,pj->p", grads_inc, cov, grads_inc)
    var_az = np.einsum("pi,ij,pj->p", grads_az, cov, grads_az)
    return var_inc, var_az


@dataclass(frozen=True)
class Stats:
    """Of |error| in degrees over all probes and validation poses."""

    median: float
    p95: float
    max: float
    rms: float

    @classmethod
    def of(cls, errors: NDArray) -> Stats:
        e = np.abs(errors[~np.isnan(errors)])
        if not len(e):
            return cls(np.nan, np.nan, np.nan, np.nan)
        return cls(
            float(np.median(e)),
            float(np.percentile(e, 95)),
            float(e.max()),
            float(np.sqrt(np.mean(e**2))),
        )


@dataclass(frozen=True)
class MethodResult:
    method: str
    inc: Stats
    tf: Stats
    az: Stats
    noise_free_max_deg: dict[str, float]  # inc, tf, az
    crb_inc_rms_deg: float
    crb_az_rms_deg: float
    refused: int  # fits that raised a CalibrationError (counted, not scored)
    refusals: tuple[str, ...] = ()

    @property
    def inc_ratio(self) -> float:
        return self.inc.rms / self.crb_inc_rms_deg

    @property
    def az_ratio(self) -> float:
        return self.az.rms / self.crb_az_rms_deg


@dataclass(frozen=True)
class BenchResult:
    settings: BenchSettings
    poses: int
    validation_poses: int
    methods: tuple[MethodResult, ...]
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        def method(m: MethodResult) -> dict:
            d = asdict(m)
            d["refusals"] = list(m.refusals)
            d["inc_rms_over_crb"] = m.inc_ratio
            d["az_rms_over_crb"] = m.az_ratio
            return d

        return {
            "settings": asdict(self.settings),
            "acc_sigma_counts": self.settings.acc_sigma_counts,
            "mag_sigma_counts": self.settings.mag_sigma_counts,
            "calibration_poses": self.poses,
            "validation_poses": self.validation_poses,
            "methods": [method(m) for m in self.methods],
            **self.extra,
        }


def run(
    poses_deg: ArrayLike,
    settings: BenchSettings = BenchSettings(),
    methods: tuple[str, ...] = METHODS,
    progress: Callable[[int, int], None] | None = None,
) -> BenchResult:
    """The benchmark on one calibration pose set; ``progress(k, n)`` after each probe."""
    poses = np.asarray(poses_deg, float)
    grid = validation_grid()
    limits = qc.Limits(
        azimuth_max_inclination_deg=settings.azimuth_max_inclination_deg,
        toolface_max_inclination_deg=settings.azimuth_max_inclination_deg,
    )
    rng = np.random.default_rng(settings.seed)
    nominal = Nominal(ACC_COUNTS_PER_G, MAG_COUNTS_PER_UT)
    options = fit_options(settings, len(poses))
    errors = {m: {"noisy": [], "clean": []} for m in methods}
    refusals: dict[str, list[str]] = {m: [] for m in methods}
    var_inc, var_az = [], []
    for k in range(settings.probes):
        truth = draw_probe_truth(rng)
        clean = simulate(truth, poses, settings.dip_deg, settings.total_field_ut)
        noisy = capture(truth, poses, settings, rng)[:2]
        for method in methods:
            for kind, (acc, mag) in (("noisy", noisy), ("clean", clean)):
                # noise-free captures carry no noise: the fit estimates it (as ~0)
                kwargs = options if kind == "noisy" else {
                    "total_field_ut": settings.total_field_ut, "nominal": nominal
                }
                try:
                    c = fit(poses, acc, mag, method=method, **kwargs)  # type: ignore[arg-type]
                except CalibrationError as exc:
                    refusals[method].append(f"probe {k} ({kind}): {exc}")
                    continue
                e = truth_errors(
                    c, truth, grid, settings.dip_deg, settings.total_field_ut, limits
                )
                errors[method][kind].append((e.inc_err_deg, e.tf_err_deg, e.az_err_deg))
        vi, vz = cramer_rao(truth, poses, grid, settings)
        keep = np.abs(grid[:, 1]) <= settings.azimuth_max_inclination_deg
        var_inc.append(vi)
        var_az.append(vz[keep])
        if progress is not None:
            progress(k + 1, settings.probes)
    crb_inc = float(np.sqrt(np.mean(var_inc)))
    crb_az = float(np.sqrt(np.mean(var_az)))

    def stack(rows: list, i: int) -> NDArray:
        return np.concatenate([r[i] for r in rows]) if rows else np.array([np.nan])

    results = []
    for method in methods:
        noisy, clean = errors[method]["noisy"], errors[method]["clean"]
        results.append(
            MethodResult(
                method,
                Stats.of(stack(noisy, 0)),
                Stats.of(stack(noisy, 1)),
                Stats.of(stack(noisy, 2)),
                {
                    "inc": Stats.of(stack(clean, 0)).max,
                    "tf": Stats.of(stack(clean, 1)).max,
                    "az": Stats.of(stack(clean, 2)).max,
                },
                crb_inc,
                crb_az,
                len(refusals[method]),
                tuple(refusals[method][:5]),
            )
        )
    return BenchResult(settings, len(poses), len(grid), tuple(results))
