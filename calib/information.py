"""The information a pose set carries about the joint model, and the Cramér–Rao bound.

Everything here is linearised at a nominal probe (S = identity, no bias: the model is
invariant to the sensitivities, and the probe's errors of a few per cent or degrees
change the figures little), in normalised units: gravity in g, the field in units of
the total field.

The joint model (``calib.refine.RawModel``: the 24 coefficients and the dip, plus the
stand's azimuth and inclination zero offsets) predicts the mean raw readings of each pose.
A pose captured with ``samples`` samples contributes ``Jᵢᵀ Cᵢ⁻¹ Jᵢ`` to the Fisher
information, with Jᵢ the Jacobian of its six readings and Cᵢ their covariance: the
sensors' noise divided by the samples, plus the stand's repeatability (each move ends a
random angle per axis away from its read-back, which moves both sensors' readings
together). Its inverse bounds the covariance of any unbiased fit (Cramér–Rao); projected
on the gradient of an output (INC, TF, AZ, |G|, |B|, dip) at an orientation, it bounds
that output's error there. ``crb`` does this over the whole orientation space (a grid; TF
and AZ up to the azimuth bound in |INC|), with the rotation group's uniform weights for
the RMS. ``calib.design`` chooses poses by it; ``calib.blind`` bounds what verification
cannot see.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib import frames
from calib.qc import Limits
from calib.quantities import QUANTITIES
from calib.refine import (
    AZIMUTH_ZERO_PARAM,
    DIP_PARAM,
    INCLINATION_ZERO_PARAM,
    PoseNoise,
    RawModel,
)
from calib.stand import N_GEOMETRY
from calib.stand import NAMES as GEOMETRY_NAMES

# the geometry's columns per degree (the tilts) and per 1000 ppm (the scales)
GEOMETRY_UNITS = np.array([np.pi / 180.0, np.pi / 180.0, 1e-3, 1e-3, 1e-3])

OUTPUTS = ("inc", "tf", "az", "gravity", "field", "dip")
OUTPUT_UNITS = {"inc": "°", "tf": "°", "az": "°", "gravity": "g", "field": "of F", "dip": "°"}
# the outputs whose errors depend on the azimuth: checked only up to the azimuth bound
_STEEP_SKIPPED = ("tf", "az")


@dataclass(frozen=True)
class Noise:
    """What the captures are made of. Defaults: the simulated bench's default probe and
    stand."""

    acc_g: float = 0.5e-3  # per sample, 1σ per axis
    mag_ut: float = 0.05  # per sample, 1σ per axis
    stand_deg: float = 0.003  # the stand's repeatability: per move and axis, 1σ
    dip_deg: float = 58.0  # the site's field
    total_field_ut: float = 52.0


@dataclass(frozen=True)
class JointModel:
    """What the joint fit estimates besides the 24 coefficients."""

    dip: bool = True
    stand_offsets: bool = True  # the stand's azimuth zero (against north) and inclination zero
    # the stand's geometry (calib.stand: two axis tilts per degree, three scales per 1000 ppm)
    stand_geometry: bool = False

    @property
    def names(self) -> tuple[str, ...]:
        per_sensor = [f"S{i}{j}" for i in "xyz" for j in "xyz"] + ["bx", "by", "bz"]
        names = [f"{sensor}_{k}" for sensor in ("acc", "mag") for k in per_sensor]
        if self.dip:
            names.append("dip")
        if self.stand_offsets:
            names += ["azimuth_zero", "inclination_zero"]
        if self.stand_geometry:
            names += list(GEOMETRY_NAMES)
        return tuple(names)

    @property
    def n_params(self) -> int:
        return len(self.names)


@dataclass(frozen=True)
class Targets:
    """Accuracy targets (1σ weights of the I-optimal criterion); None leaves an output out."""

    inc_deg: float | None = 0.03
    tf_deg: float | None = None
    az_deg: float | None = 0.15

    def weights(self) -> dict[str, float]:
        pairs = (("inc", self.inc_deg), ("tf", self.tf_deg), ("az", self.az_deg))
        return {k: 1.0 / v**2 for k, v in pairs if v}


_LIMIT_FIELDS = {q.key: q.limit_key for q in QUANTITIES}


DEFAULT_LIMITS = Limits()


def limit_of(limits: Limits, output: str) -> float:
    """The verification limit of an output ("inc", "tf", "az", "gravity", "field", "dip")."""
    return float(getattr(limits, _LIMIT_FIELDS[output]))


# ---------------------------------------------------------------- grids


def weighted_grid(
    step_az_deg: float = 15.0, step_inc_deg: float = 5.0, step_tf_deg: float = 30.0
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The orientation space as a grid (``calib.frames.orientation_grid``, inclination
    −90° … 90° inclusive) and the rotation group's uniform weights (cos INC, normalised)."""
    grid = frames.orientation_grid(step_az_deg, step_inc_deg, step_tf_deg)
    w = np.cos(np.radians(grid[:, 1]))
    return grid, w / w.sum()


def orientation_distance_deg(a_deg: ArrayLike, b_deg: ArrayLike) -> NDArray[np.float64]:
    """Rotation angle between poses (broadcast): how far apart two orientations are."""
    ra = frames.rotation_matrix(*np.moveaxis(np.asarray(a_deg, float), -1, 0))
    rb = frames.rotation_matrix(*np.moveaxis(np.asarray(b_deg, float), -1, 0))
    trace = np.einsum("...ji,...ji->...", ra, rb)
    return np.degrees(np.arccos(np.clip((trace - 1.0) / 2.0, -1.0, 1.0)))


# ---------------------------------------------------------------- the joint model, linearised


def _nominal(poses_deg: NDArray, noise: Noise) -> tuple[RawModel, NDArray]:
    model = RawModel.for_poses(poses_deg, 1.0)
    eye = np.eye(3)
    return model, RawModel.pack(eye, np.zeros(3), eye, np.zeros(3), noise.dip_deg)


def _readings(poses_deg: NDArray, noise: Noise) -> NDArray:
    """(n, 6) ideal normalised readings: gravity (g) and field (units of F)."""
    g = frames.gravity_vector(*poses_deg.T)
    b = frames.field_vector(*poses_deg.T, noise.dip_deg)
    return np.hstack([g, b])


def pose_jacobians(poses_deg: ArrayLike, noise: Noise, model: JointModel) -> NDArray:
    """(n, 6, p): d(readings of each pose)/d(parameters) at the nominal probe
    (``calib.refine``'s joint model; the stand offsets per degree, the dip per radian)."""
    p = np.asarray(poses_deg, float).reshape(-1, 3)
    raw_model, theta = _nominal(p, noise)
    jac = raw_model.jacobian(theta)  # (n, 6, 27): coefficients, dip, offsets (per radian)
    columns = list(range(24)) + ([DIP_PARAM] if model.dip else [])
    per_pose = jac[:, :, columns]
    if model.stand_offsets:
        offsets = jac[:, :, [AZIMUTH_ZERO_PARAM, INCLINATION_ZERO_PARAM]] * (np.pi / 180.0)
        per_pose = np.concatenate([per_pose, offsets], axis=2)
    if model.stand_geometry:
        free = replace(raw_model, fit_geometry=True)
        g = free.jacobian(np.concatenate([theta, np.zeros(N_GEOMETRY)]))[:, :, free.geometry_params]
        per_pose = np.concatenate([per_pose, g * GEOMETRY_UNITS], axis=2)
    return per_pose


def reading_covariance(
    poses_deg: ArrayLike, samples: ArrayLike, noise: Noise
) -> NDArray[np.float64]:
    """(n, 6, 6): covariance of each pose's mean readings (normalised units): the sensors'
    noise over the samples and the stand's repeatability (``calib.refine``'s model)."""
    p = np.asarray(poses_deg, float).reshape(-1, 3)
    n_s = np.broadcast_to(np.asarray(samples, float), (len(p),))
    if np.any(n_s < 1):
        raise ValueError("every pose needs at least one sample")
    raw_model, theta = _nominal(p, noise)
    root = np.sqrt(n_s)[:, None]
    pose_noise = PoseNoise.of(
        len(p),
        noise.acc_g / root,
        noise.mag_ut / noise.total_field_ut / root,
        noise.stand_deg,
    )
    return raw_model.covariance(theta, pose_noise)


def whitened_jacobians(
    poses_deg: ArrayLike, samples: ArrayLike, noise: Noise, model: JointModel
) -> NDArray[np.float64]:
    """(n, p, 6) Uᵢ with ``UᵢUᵢᵀ`` the Fisher information of pose i."""
    jac = pose_jacobians(poses_deg, noise, model)
    chol = np.linalg.cholesky(reading_covariance(poses_deg, samples, noise))
    return np.swapaxes(np.linalg.solve(chol, jac), 1, 2)


def information(
    poses_deg: ArrayLike, samples: ArrayLike, noise: Noise, model: JointModel
) -> NDArray[np.float64]:
    """The Fisher information (p, p) of a pose set in the joint model."""
    u = whitened_jacobians(poses_deg, samples, noise, model)
    return np.einsum("npk,nqk->pq", u, u)


def _angles(g: NDArray, b: NDArray) -> NDArray:
    """(…, 6) the outputs of calibrated vectors: INC, TF, AZ (°), |G| (g), |B| (F), dip (°)."""
    return np.stack(
        [
            frames.inclination_deg(g),
            np.degrees(np.arctan2(g[..., 1], g[..., 2])),
            frames.azimuth_deg(g, b),
            np.linalg.norm(g, axis=-1),
            np.linalg.norm(b, axis=-1),
            frames.dip_deg(g, b),
        ],
        -1,
    )


def output_gradients(
    orientations_deg: ArrayLike, noise: Noise, model: JointModel, azimuth_max_inclination_deg: float
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """(n, 6, p) gradients of the outputs of calibrated readings at each orientation with
    respect to the parameters (zero for the dip and the stand offsets: they are not in the
    probe), and (n, 6) where each output is defined (TF and AZ up to the azimuth bound)."""
    o = np.asarray(orientations_deg, float).reshape(-1, 3)
    readings = _readings(o, noise)
    g, b = readings[:, :3], readings[:, 3:]
    h = 1e-7
    partial = np.zeros((len(o), 6, 6))  # d(output)/d(calibrated g, b)
    with np.errstate(invalid="ignore"):
        for k in range(6):
            step = np.zeros(6)
            step[k] = h
            up = _angles(g + step[:3], b + step[3:])
            down = _angles(g - step[:3], b - step[3:])
            diff = up - down
            diff[:, 1:3] = frames.wrap_deg(diff[:, 1:3])
            partial[:, :, k] = diff / (2 * h)
    defined = np.ones((len(o), 6), bool)
    steep = np.abs(o[:, 1]) > azimuth_max_inclination_deg
    for name in _STEEP_SKIPPED:
        defined[steep, OUTPUTS.index(name)] = False
    partial[~defined] = 0.0
    partial = np.nan_to_num(partial)
    grad = np.zeros((len(o), 6, model.n_params))
    # calibrated = S·(raw − b) with S = I, raw = ideal: d/dS_kl = e_k·raw_l, d/db = −I
    for start, vec, cols in ((0, g, slice(0, 3)), (12, b, slice(3, 6))):
        dphi = partial[:, :, cols]  # (n, 6, 3)
        grad[:, :, start : start + 9] = np.einsum("nak,nl->nakl", dphi, vec).reshape(len(o), 6, 9)
        grad[:, :, start + 9 : start + 12] = -dphi
    return grad, defined


# ---------------------------------------------------------------- the Cramér–Rao bound


@dataclass(frozen=True)
class OutputBound:
    rms: float  # over the orientation space, uniform weights
    max: float
    worst_pose_deg: tuple[float, float, float]


@dataclass(frozen=True)
class CramerRao:
    """1σ lower bounds of each output's error over the orientation space."""

    outputs: dict[str, OutputBound]
    rank_deficient: bool  # the set does not determine every parameter

    def to_dict(self) -> dict:
        return {
            "rank_deficient": self.rank_deficient,
            **{
                k: {"rms": v.rms, "max": v.max, "worst_pose_deg": list(v.worst_pose_deg)}
                for k, v in self.outputs.items()
            },
        }


def covariance(info: NDArray) -> tuple[NDArray, bool]:
    """The inverse of an information matrix (equilibrated); True if it is singular."""
    d = np.sqrt(np.maximum(np.diag(info), 1e-300))
    scaled = info / d[:, None] / d[None, :]
    sv = np.linalg.svd(scaled, compute_uv=False)
    singular = sv[-1] < 1e-10 * sv[0]
    inv = np.linalg.pinv(scaled, rcond=1e-12, hermitian=True)
    return inv / d[:, None] / d[None, :], bool(singular)


def output_sigma(
    poses_deg: ArrayLike,
    samples: ArrayLike,
    orientations_deg: ArrayLike,
    noise: Noise = Noise(),
    model: JointModel = JointModel(),
    azimuth_max_inclination_deg: float = 80.0,
) -> tuple[NDArray[np.float64], bool]:
    """(n, 6) the Cramér–Rao bound (1σ) of each output at each orientation (NaN where
    undefined) for a calibration set, and whether the set leaves a parameter undetermined."""
    cov, singular = covariance(information(poses_deg, samples, noise, model))
    grad, defined = output_gradients(orientations_deg, noise, model, azimuth_max_inclination_deg)
    var = np.einsum("nap,pq,naq->na", grad, cov, grad)
    return np.where(defined, np.sqrt(np.maximum(var, 0.0)), np.nan), singular


def crb(
    poses_deg: ArrayLike,
    samples: ArrayLike,
    noise: Noise = Noise(),
    model: JointModel = JointModel(),
    azimuth_max_inclination_deg: float = 80.0,
    grid: tuple[NDArray, NDArray] | None = None,
) -> CramerRao:
    """The Cramér–Rao bound of a calibration set over the orientation space."""
    o, w = grid if grid is not None else weighted_grid()
    sigma, singular = output_sigma(poses_deg, samples, o, noise, model, azimuth_max_inclination_deg)
    out = {}
    for k, name in enumerate(OUTPUTS):
        keep = ~np.isnan(sigma[:, k])
        wk = w[keep] / w[keep].sum()
        s = sigma[keep, k]
        worst = int(np.argmax(s))
        out[name] = OutputBound(
            float(np.sqrt(np.sum(wk * s**2))),
            float(s[worst]),
            tuple(float(x) for x in o[keep][worst]),  # type: ignore[arg-type]
        )
    return CramerRao(out, singular)


def criterion_matrix(
    noise: Noise,
    model: JointModel,
    targets: Targets,
    azimuth_max_inclination_deg: float = 80.0,
    grid: tuple[NDArray, NDArray] | None = None,
) -> NDArray[np.float64]:
    """M with ``trace(M·Cov)`` the I-optimal criterion: the mean CRB variance of the
    targeted outputs over the orientation space, each divided by its target²."""
    o, w = grid if grid is not None else weighted_grid()
    grad, defined = output_gradients(o, noise, model, azimuth_max_inclination_deg)
    m = np.zeros((model.n_params, model.n_params))
    for name, weight in targets.weights().items():
        k = OUTPUTS.index(name)
        wk = np.where(defined[:, k], w, 0.0)
        wk = wk / wk.sum()
        m += weight * np.einsum("n,np,nq->pq", wk, grad[:, k], grad[:, k])
    return m
