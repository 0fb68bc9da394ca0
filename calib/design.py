"""Pose-set design: which poses to calibrate and validate on, and what they guarantee.

Everything here is linearised at a nominal probe (S = identity, no bias: the model is
invariant to the sensitivities, and the probe's errors of a few per cent or degrees
change the figures little), in normalised units: gravity in g, the field in units of
the total field.

**Information.** The joint model (``calib.refine.RawModel``: the 24 coefficients and the
dip, plus the stand's azimuth and inclination zero offsets) predicts the mean raw
readings of each pose. A pose captured with ``samples`` samples contributes
``Jᵢᵀ Cᵢ⁻¹ Jᵢ`` to the Fisher information, with Jᵢ the Jacobian of its six readings and
Cᵢ their covariance: the sensors' noise divided by the samples, plus the stand's
repeatability (each move ends a random angle per axis away from its read-back, which moves
both sensors' readings together). Its inverse bounds the covariance of any unbiased fit
(Cramér–Rao); projected on the gradient of an output (INC, TF, AZ, |G|, |B|, dip) at an
orientation, it bounds that output's error there. ``crb`` does this over the whole
orientation space (a grid; TF and AZ up to the azimuth bound in |INC|), with the
rotation group's uniform weights for the RMS.

**Selection.** Calibration poses are chosen from a grid of candidates within the stand's
travel by an exchange algorithm (Fedorov): each pose in turn is swapped for the candidate
that improves the criterion most, until no swap helps, from several random starts. The
criterion is I-optimal (the mean CRB variance of INC and AZ over the orientation space,
each against its accuracy target) or D-optimal (−log det of the information), multiplied
by the tour time of the set (``calib.tour``): variance × time is indifferent to how many
poses there are, so it trades information against stand time at the rate that adding
poses would. Each swap is scored with rank-6 (Woodbury) updates over all candidates at
once, and with the time of inserting the candidate into the current tour.

**Validation and blind directions.** Verification passes when every validation pose's
INC, TF, AZ, |G|, |B| and dip error is within its limit. Linearised, the errors are
``g·δ`` for a coefficient error δ (24 numbers; the fit's own stand offsets and dip shift
the AZ, INC and dip errors of every validation pose alike, so they are free too). A
coefficient error is *blind* if it passes verification while the probe is out of a limit
somewhere: ``blind_directions`` finds, per output, the largest error anywhere in the
orientation space under the constraint that every validation pose passes (linear
programs over δ, alternating with a search over orientations), and reports it against
the limit. An output that some coefficient error changes while no validation
measurement sees it is unbounded: a validation set with such a direction is refused.
Validation poses are chosen with the same exchange, on the ellipsoidal counterpart of
that worst case (the mean over the orientation space of gᵀQ⁻¹g, Q the validation
measurements' Gram matrix in units of their limits), away from the calibration poses.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import linprog

from calib import ellipsoid, frames, tour
from calib.qc import QUANTITIES, Limits
from calib.refine import (
    AZIMUTH_ZERO_PARAM,
    DIP_PARAM,
    INCLINATION_ZERO_PARAM,
    PoseNoise,
    RawModel,
)

OUTPUTS = ("inc", "tf", "az", "gravity", "field", "dip")
OUTPUT_UNITS = {"inc": "°", "tf": "°", "az": "°", "gravity": "g", "field": "of F", "dip": "°"}
# the outputs whose errors depend on the azimuth: checked only up to the azimuth bound
_STEEP_SKIPPED = ("tf", "az")
_RIDGE = 1e-9  # on the equilibrated information: keeps a start set invertible, else nothing


@dataclass(frozen=True)
class Noise:
    """What the captures are made of. Defaults: the simulated INC-3AM on the RS-3."""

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

    @property
    def names(self) -> tuple[str, ...]:
        per_sensor = [f"S{i}{j}" for i in "xyz" for j in "xyz"] + ["bx", "by", "bz"]
        names = [f"{sensor}_{k}" for sensor in ("acc", "mag") for k in per_sensor]
        if self.dip:
            names.append("dip")
        if self.stand_offsets:
            names += ["azimuth_zero", "inclination_zero"]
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


_LIMIT_FIELDS = {name: limit for name, _, limit, _ in QUANTITIES}


DEFAULT_LIMITS = Limits()


def limit_of(limits: Limits, output: str) -> float:
    """The verification limit of an output ("inc", "tf", "az", "gravity", "field", "dip")."""
    return float(getattr(limits, _LIMIT_FIELDS[output]))


# ---------------------------------------------------------------- grids


def orientation_grid(
    step_az_deg: float = 15.0, step_inc_deg: float = 5.0, step_tf_deg: float = 30.0
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The orientation space as a grid (n, 3) and the rotation group's uniform weights
    (cos INC, normalised), inclination −90° … 90° inclusive."""
    a, i, t = np.meshgrid(
        np.arange(0.0, 360.0, step_az_deg),
        np.linspace(-90.0, 90.0, round(180.0 / step_inc_deg) + 1),
        np.arange(0.0, 360.0, step_tf_deg),
        indexing="ij",
    )
    grid = np.column_stack([a.ravel(), i.ravel(), t.ravel()])
    w = np.cos(np.radians(grid[:, 1]))
    return grid, w / w.sum()


def candidate_poses(
    kin: tour.StandKinematics,
    step_az_deg: float = 30.0,
    step_inc_deg: float = 15.0,
    step_tf_deg: float = 30.0,
) -> NDArray[np.float64]:
    """Candidate poses on a grid, within the stand's travel; at ±90° inclination, where
    only azimuth − toolface matters, one per distinct orientation."""
    grid, _ = orientation_grid(step_az_deg, step_inc_deg, step_tf_deg)
    grid = grid[kin.reachable(grid)]
    vertical = np.abs(np.abs(grid[:, 1]) - 90.0) < 1e-9
    keep = ~vertical | (grid[:, 2] == 0.0)
    return grid[keep]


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
    o, w = grid if grid is not None else orientation_grid()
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
    o, w = grid if grid is not None else orientation_grid()
    grad, defined = output_gradients(o, noise, model, azimuth_max_inclination_deg)
    m = np.zeros((model.n_params, model.n_params))
    for name, weight in targets.weights().items():
        k = OUTPUTS.index(name)
        wk = np.where(defined[:, k], w, 0.0)
        wk = wk / wk.sum()
        m += weight * np.einsum("n,np,nq->pq", wk, grad[:, k], grad[:, k])
    return m


# ---------------------------------------------------------------- exchange

# Stage 1 of the fit refuses readings whose ellipsoid is not determined (calib.ellipsoid:
# quadric margin 0.01, spread 0.02); a design keeps five times that, so noise and the
# probe's own errors cannot tip it.
MIN_QUADRIC_MARGIN = 5 * ellipsoid.MIN_QUADRIC_MARGIN
MIN_SPREAD = 5 * ellipsoid.MIN_SPREAD
_GEOMETRY_PENALTY = 10.0  # on the logarithmic objective: far more than any trade-off


def quadric_margin(vectors: NDArray) -> NDArray:
    """(M,) calib.ellipsoid's quadric margin of M sets of directions (M, n, 3) at once
    (affine-invariant, so the ideal directions stand for any probe's readings); 0 for a
    set whose spread is below ``MIN_SPREAD``."""
    x = vectors - vectors.mean(axis=1, keepdims=True)
    cov = np.einsum("mni,mnj->mij", x, x) / vectors.shape[1]
    eig, vec = np.linalg.eigh(cov)
    flat = eig[:, 0] < MIN_SPREAD * eig[:, -1]
    eig = np.maximum(eig, 1e-12 * eig[:, -1:])
    z = np.einsum("mni,mij->mnj", x, vec) / np.sqrt(eig)[:, None, :]
    a, b, w = z[..., 0], z[..., 1], z[..., 2]
    r2 = np.sqrt(2.0)
    design = np.stack(
        [a * a, b * b, w * w, r2 * a * b, r2 * a * w, r2 * b * w, a, b, w, np.ones_like(a)], -1
    )
    sv = np.linalg.svd(design, compute_uv=False)
    margin = sv[:, -2] / np.sqrt(vectors.shape[1]) if sv.shape[1] >= 2 else np.zeros(len(x))
    return np.where(flat, 0.0, margin)


class _MoveCosts:
    """Move times between the start (node 0) and candidates (node c + 1), computed a row
    at a time as tours need them (a full matrix of a fine grid would not fit)."""

    def __init__(self, candidates: NDArray, kin: tour.StandKinematics) -> None:
        self.nodes = np.vstack([np.asarray(kin.home_deg, float).reshape(1, 3), candidates])
        self.kin = kin
        self._rows: dict[int, NDArray] = {}

    def row(self, node: int) -> NDArray:
        if node not in self._rows:
            self._rows[node] = tour.move_time_s(self.nodes[node], self.nodes, self.kin)
        return self._rows[node]

    def sub(self, nodes: list[int]) -> NDArray:
        return np.array([self.row(a)[nodes] for a in nodes])


@dataclass
class _TourState:
    """A tour over candidate indices, for pricing swaps by insertion."""

    costs: _MoveCosts
    dwell: NDArray  # (N,) sampling time at each candidate
    path: list[int]  # candidate indices in visiting order

    def _nodes(self) -> list[int]:
        return [0, *(c + 1 for c in self.path)]

    @property
    def time_s(self) -> float:
        moves = sum(self.costs.row(a)[b] for a, b in itertools.pairwise(self._nodes()))
        return float(moves + self.dwell[self.path].sum())

    def without(self, c: int) -> _TourState:
        return _TourState(self.costs, self.dwell, [x for x in self.path if x != c])

    def insertion_s(self) -> NDArray:
        """(N,) the least added time of inserting each candidate anywhere in the tour."""
        nodes = self._nodes()
        best = self.costs.row(nodes[-1])[1:].copy()  # appended at the end
        for a, b in itertools.pairwise(nodes):
            ra, rb = self.costs.row(a), self.costs.row(b)
            best = np.minimum(best, ra[1:] + rb[1:] - ra[b])
        return best + self.dwell

    def insert(self, c: int) -> _TourState:
        nodes = self._nodes()
        rc = self.costs.row(c + 1)
        options = [rc[nodes[-1]]]
        options += [rc[a] + rc[b] - self.costs.row(a)[b] for a, b in itertools.pairwise(nodes)]
        at = int(np.argmin(options))
        path = [*self.path, c] if at == 0 else [*self.path[: at - 1], c, *self.path[at - 1 :]]
        return _TourState(self.costs, self.dwell, path).improved()

    def improved(self) -> _TourState:
        """2-opt / Or-opt on the current path."""
        if len(self.path) < 2:
            return self
        order = tour.improve_order(self.costs.sub(self._nodes()), initial=range(len(self.path)))
        return _TourState(self.costs, self.dwell, [self.path[k] for k in order])


@dataclass(frozen=True)
class _Problem:
    """One selection: candidates' whitened rows, the criterion, what is fixed."""

    u: NDArray  # (N, p, r) per candidate, information UUᵀ
    m: NDArray | None  # I-optimal: trace(M·Cov); None: D-optimal
    allowed: NDArray  # (N,) bool
    time_weight: float
    # calibration: (N, 3) gravity and field directions of the candidates, whose ellipsoids
    # stage 1 of the fit must determine on their own (a penalty until they do)
    directions: tuple[NDArray, NDArray] | None = None

    def geometry_penalty(self, sets: NDArray) -> NDArray:
        """(M,) for M candidate sets (M, n) of indices: 0 when both sensors' ellipsoids are
        determined with margin, growing as the margin falls short."""
        if self.directions is None:
            return np.zeros(len(sets))
        margin = np.minimum(*(quadric_margin(d[sets]) for d in self.directions))
        return _GEOMETRY_PENALTY * np.maximum(0.0, 1.0 - margin / MIN_QUADRIC_MARGIN)

    @property
    def n_params(self) -> int:
        return self.u.shape[1]

    def value(self, info: NDArray) -> float:
        ridged = info + _RIDGE * np.eye(len(info))
        if self.m is None:
            return -float(np.linalg.slogdet(ridged)[1])
        return float(np.trace(self.m @ np.linalg.inv(ridged)))

    def added(self, info: NDArray) -> NDArray:
        """(N,) the criterion after adding each candidate to ``info``."""
        p = len(info)
        c = np.linalg.inv(info + _RIDGE * np.eye(p))
        cu = c @ self.u  # (N, p, r), batched matrix products
        ut = np.swapaxes(self.u, 1, 2)
        a = ut @ cu + np.eye(self.u.shape[2])
        if self.m is None:
            _sign, logdet = np.linalg.slogdet(a)
            base = np.linalg.slogdet(info + _RIDGE * np.eye(p))[1]
            return -(base + logdet)
        b = np.swapaxes(cu, 1, 2) @ (self.m @ cu)
        return float(np.trace(self.m @ c)) - np.trace(np.linalg.solve(a, b), axis1=1, axis2=2)

    def objective(self, crit: ArrayLike, time_s: ArrayLike) -> NDArray:
        crit = np.asarray(crit, float)
        if self.m is None:  # −log det / p: the logarithm of a variance per parameter
            return crit / self.n_params + self.time_weight * np.log(time_s)
        return np.log(np.maximum(crit, 1e-300)) + self.time_weight * np.log(time_s)


def _exchange(
    problem: _Problem,
    size: int,
    tour0: _TourState,
    rng: np.random.Generator,
    starts: int,
    progress: Callable[[], None] | None = None,
) -> tuple[list[int], float]:
    """Best ``size`` candidates to add to ``tour0``'s poses: (indices, objective)."""
    allowed = np.flatnonzero(problem.allowed)
    if len(allowed) < size:
        raise ValueError(f"only {len(allowed)} candidate poses for a set of {size}")
    best: tuple[list[int], float] = ([], np.inf)
    for _ in range(starts):
        chosen = list(rng.choice(allowed, size, replace=False))
        state = tour0
        for c in chosen:
            state = state.insert(int(c))
        info = sum(problem.u[c] @ problem.u[c].T for c in chosen)

        def score(info: NDArray, state: _TourState, chosen: list[int]) -> float:
            value = problem.objective(problem.value(info), state.time_s)
            return float(value + problem.geometry_penalty(np.array([chosen]))[0])

        current = score(info, state, chosen)
        improved = True
        while improved:
            improved = False
            for c in list(rng.permutation(chosen)):
                info_minus = info - problem.u[c] @ problem.u[c].T
                crit = problem.added(info_minus)
                rest = state.without(int(c))
                time_s = rest.time_s + rest.insertion_s()
                obj = problem.objective(crit, time_s)
                mask = problem.allowed.copy()
                mask[chosen] = False
                mask[c] = True
                obj[~mask] = np.inf
                new = _best_with_geometry(problem, obj, chosen, chosen.index(c))
                if new != c and obj[new] < current - 1e-9 * abs(current):
                    chosen[chosen.index(c)] = new
                    info = info_minus + problem.u[new] @ problem.u[new].T
                    state = rest.insert(new)
                    current = score(info, state, chosen)
                    improved = True
        if current < best[1]:
            best = ([int(c) for c in chosen], current)
        if progress is not None:
            progress()
    return best


def _best_with_geometry(problem: _Problem, obj: NDArray, chosen: list[int], slot: int) -> int:
    """The candidate for ``slot`` with the least objective plus geometry penalty. The
    penalty is never negative, so only the candidates best on the objective need it:
    batches in objective order until the next batch cannot beat the best found."""
    if problem.directions is None:
        return int(np.argmin(obj))
    order = np.argsort(obj)
    best, best_value = int(order[0]), np.inf
    for start in range(0, len(order), 64):
        batch = order[start : start + 64]
        if not np.isfinite(obj[batch[0]]) or obj[batch[0]] >= best_value:
            break
        sets = np.repeat(np.array([chosen]), len(batch), axis=0)
        sets[:, slot] = batch
        total = obj[batch] + problem.geometry_penalty(sets)
        k = int(np.argmin(total))
        if total[k] < best_value:
            best, best_value = int(batch[k]), float(total[k])
    return best


# ---------------------------------------------------------------- validation rows, blind directions


def validation_rows(
    poses_deg: ArrayLike, noise: Noise, limits: Limits
) -> tuple[NDArray[np.float64], list[tuple[int, str]]]:
    """(m, 27) the verification measurements at validation poses, each in units of its
    limit, as linear functions of the 24 coefficients and the fit's own azimuth zero,
    inclination zero and dip (which shift every pose's AZ, INC and dip error alike); and
    which (pose, output) each row is."""
    p = np.asarray(poses_deg, float).reshape(-1, 3)
    model = JointModel(dip=False, stand_offsets=False)
    grad, defined = output_gradients(p, noise, model, limits.azimuth_max_inclination_deg)
    rows, which = [], []
    shifts = {"az": 24, "inc": 25, "dip": 26}
    for i in range(len(p)):
        for k, name in enumerate(OUTPUTS):
            if not defined[i, k]:
                continue
            row = np.zeros(27)
            row[:24] = grad[i, k]
            if name in shifts:
                row[shifts[name]] = -1.0
            rows.append(row / limit_of(limits, name))
            which.append((i, name))
    return np.array(rows).reshape(-1, 27), which


def _validation_problem_rows(candidates: NDArray, noise: Noise, limits: Limits) -> NDArray:
    """(N, 27, 6) each candidate's validation rows as columns (zero where undefined)."""
    model = JointModel(dip=False, stand_offsets=False)
    grad, defined = output_gradients(candidates, noise, model, limits.azimuth_max_inclination_deg)
    u = np.zeros((len(candidates), 27, 6))
    u[:, :24, :] = np.swapaxes(grad, 1, 2)
    for name, col in (("az", 24), ("inc", 25), ("dip", 26)):
        u[:, col, OUTPUTS.index(name)] = -1.0
    for k, name in enumerate(OUTPUTS):
        u[:, :, k] /= limit_of(limits, name)
    u[~np.repeat(defined[:, None, :], 27, axis=1)] = 0.0
    return u


def _validation_matrix(noise: Noise, limits: Limits, grid: tuple[NDArray, NDArray]) -> NDArray:
    """M of the validation criterion: mean over the orientation space of Σ gᵀQ⁻¹g over
    the outputs, each in units of its limit."""
    o, w = grid
    model = JointModel(dip=False, stand_offsets=False)
    grad, defined = output_gradients(o, noise, model, limits.azimuth_max_inclination_deg)
    m = np.zeros((27, 27))
    for k, name in enumerate(OUTPUTS):
        wk = np.where(defined[:, k], w, 0.0)
        wk = wk / wk.sum()
        g = grad[:, k] / limit_of(limits, name)
        m[:24, :24] += np.einsum("n,np,nq->pq", wk, g, g)
    return m


@dataclass(frozen=True)
class BlindOutput:
    worst: float  # the largest error anywhere with every validation pose passing (unit)
    ratio: float  # worst / limit (inf: unbounded)
    pose_deg: tuple[float, float, float]  # where
    # the coefficient error (27: the 24 coefficients in calib.refine's order, normalised
    # units, then the fit's azimuth zero, inclination zero and dip, °) that does it; for an
    # unbounded output a unit direction no validation measurement sees
    error: NDArray[np.float64] = field(default_factory=lambda: np.zeros(27), compare=False)

    @property
    def unbounded(self) -> bool:
        return not np.isfinite(self.ratio)


@dataclass(frozen=True)
class BlindReport:
    outputs: dict[str, BlindOutput]

    @property
    def blind(self) -> tuple[str, ...]:
        """The outputs that a coefficient error can change unseen by verification."""
        return tuple(k for k, v in self.outputs.items() if v.unbounded)

    def to_dict(self) -> dict:
        return {
            k: {
                "worst": v.worst if np.isfinite(v.worst) else None,
                "over_limit": v.ratio if np.isfinite(v.ratio) else None,
                "pose_deg": list(v.pose_deg),
            }
            for k, v in self.outputs.items()
        }


def blind_directions(
    validation_deg: ArrayLike,
    noise: Noise = Noise(),
    limits: Limits = DEFAULT_LIMITS,
    grid: NDArray | None = None,
    starts: int = 8,
) -> BlindReport:
    """Per output, the largest error anywhere in the orientation space that a coefficient
    error can cause while every validation pose passes (linearised).

    For a fixed orientation it is a linear program over the coefficient error; over the
    orientations the maximum is found by alternating: the program at an orientation gives
    an error vector, the grid gives the orientation where that vector is worst, until the
    value stops growing, from the ``starts`` orientations the ellipsoidal bound ranks worst.
    """
    if not len(np.asarray(validation_deg, float).reshape(-1, 3)):
        raise ValueError("blind directions need at least one validation pose")
    rows, _ = validation_rows(validation_deg, noise, limits)
    o = grid if grid is not None else orientation_grid(15.0, 5.0, 30.0)[0]
    model = JointModel(dip=False, stand_offsets=False)
    grad, defined = output_gradients(o, noise, model, limits.azimuth_max_inclination_deg)
    g_all = np.zeros((len(o), 6, 27))
    g_all[:, :, :24] = grad
    _, sv, vt = np.linalg.svd(rows, full_matrices=True)
    rank = int(np.sum(sv > 1e-9 * sv[0])) if len(sv) else 0
    null = vt[rank:].T  # directions no validation measurement sees
    gram_inv = np.linalg.pinv(rows.T @ rows, rcond=1e-12, hermitian=True)
    a_ub = np.vstack([rows, -rows])
    b_ub = np.ones(2 * len(rows))
    out = {}
    for k, name in enumerate(OUTPUTS):
        keep = np.flatnonzero(defined[:, k])
        g = g_all[keep, k]  # (n, 27)
        scale = np.linalg.norm(g, axis=1)
        leak = np.linalg.norm(g @ null, axis=1) / np.maximum(scale, 1e-300) if null.size else 0.0
        if np.any(leak > 1e-6):
            worst = int(np.argmax(leak))
            unseen = null @ (null.T @ g[worst])  # the part of the gradient no pose sees
            out[name] = BlindOutput(
                np.inf,
                np.inf,
                tuple(float(x) for x in o[keep[worst]]),  # type: ignore[arg-type]
                unseen / np.linalg.norm(unseen),
            )
            continue
        ellipsoid = np.sqrt(np.maximum(np.einsum("np,pq,nq->n", g, gram_inv, g), 0.0))
        best_value, best_at, best_error = 0.0, int(keep[0]), np.zeros(27)
        for start in np.argsort(ellipsoid)[::-1][:starts]:
            at, value, error = int(start), -1.0, np.zeros(27)
            while True:
                res = linprog(-g[at], A_ub=a_ub, b_ub=b_ub, bounds=(None, None), method="highs")
                if res.status != 0:  # cannot happen once every output is seen; be safe
                    raise ValueError(f"blind-direction program failed: {res.message}")
                if -res.fun <= value * (1 + 1e-9):
                    break
                # where this error is worst: at least as bad as at the program's orientation
                effect = g @ res.x
                at = int(np.argmax(np.abs(effect)))
                value, error = float(abs(effect[at])), res.x * np.sign(effect[at])
            if value > best_value:
                best_value, best_at, best_error = value, int(keep[at]), error
        limit = limit_of(limits, name)
        out[name] = BlindOutput(
            best_value,
            best_value / limit,
            tuple(float(x) for x in o[best_at]),  # type: ignore[arg-type]
            best_error,
        )
    return BlindReport(out)


# ---------------------------------------------------------------- the whole design


@dataclass(frozen=True)
class Sampling:
    calibration: int = 50  # samples per calibration pose
    validation: int = 10  # samples per validation pose
    rate_hz: float = 100.0

    def dwell_s(self, role: str) -> float:
        return getattr(self, role) / self.rate_hz


@dataclass(frozen=True)
class DesignSettings:
    calibration_poses: int = 10
    validation_poses: int = 8
    criterion: str = "i"  # "i" (I-optimal) or "d" (D-optimal)
    targets: Targets = Targets()
    limits: Limits = DEFAULT_LIMITS
    # the exchange weighs log(tour time) against log(criterion) by each of these in turn
    # (higher weights find more compact tours); the result is the attempt with the least
    # criterion × time, or, within a time budget, the least criterion that fits
    time_weights: tuple[float, ...] = (1.0, 2.0, 3.0, 4.0)
    min_separation_deg: float = 15.0  # validation poses from calibration poses
    step_az_deg: float = 15.0  # the candidate grid
    step_inc_deg: float = 15.0
    step_tf_deg: float = 15.0
    starts: int = 12  # random starts of each exchange
    seed: int = 0


@dataclass(frozen=True)
class Assessment:
    """What a pose set (both roles, in visiting order) gives."""

    poses_deg: NDArray[np.float64]  # (n, 3) in visiting order
    roles: tuple[str, ...]  # "calibration" or "validation", per pose
    time: tour.TourTime  # in this order, from home
    best: tour.Tour  # the least move time of these poses in any order
    crb: CramerRao
    blind: BlindReport | None  # None: no validation poses
    coverage: dict[str, float] = field(default_factory=dict)

    def indices(self, role: str) -> NDArray[np.intp]:
        return np.array([i for i, r in enumerate(self.roles) if r == role], dtype=np.intp)


def coverage(poses_deg: ArrayLike, noise: Noise) -> dict[str, float]:
    """How far the probe-frame gravity and field directions of the poses leave the sphere
    uncovered: the largest angle from any direction to the nearest pose's (°)."""
    p = np.asarray(poses_deg, float).reshape(-1, 3)
    # a Fibonacci sphere: 2000 nearly uniform directions
    k = np.arange(2000) + 0.5
    z = 1 - 2 * k / 2000
    phi = np.pi * (1 + 5**0.5) * k
    sphere = np.column_stack(
        [np.sqrt(1 - z * z) * np.cos(phi), np.sqrt(1 - z * z) * np.sin(phi), z]
    )
    out = {}
    for name, vec in (
        ("gravity_gap_deg", frames.gravity_vector(*p.T)),
        ("field_gap_deg", frames.field_vector(*p.T, noise.dip_deg)),
    ):
        cos = np.clip(sphere @ vec.T, -1, 1).max(axis=1)
        out[name] = float(np.degrees(np.arccos(cos.min())))
    return out


def assess(
    poses_deg: ArrayLike,
    roles: tuple[str, ...],
    kin: tour.StandKinematics,
    sampling: Sampling,
    noise: Noise = Noise(),
    model: JointModel = JointModel(),
    limits: Limits = DEFAULT_LIMITS,
) -> Assessment:
    """CRB, blind directions, coverage and tour time of a pose set as it stands."""
    p = np.asarray(poses_deg, float).reshape(-1, 3)
    if len(roles) != len(p):
        raise ValueError("one role per pose")
    cal = np.array([r == "calibration" for r in roles])
    val = np.array([r == "validation" for r in roles])
    dwell = np.where(cal, sampling.dwell_s("calibration"), sampling.dwell_s("validation"))
    bound = crb(p[cal], sampling.calibration, noise, model, limits.azimuth_max_inclination_deg)
    blind = blind_directions(p[val], noise, limits) if val.any() else None
    return Assessment(
        p,
        tuple(roles),
        tour.tour_time(p, kin, dwell),
        tour.best_order(p, kin),
        bound,
        blind,
        coverage(p[cal], noise),
    )


class BudgetError(ValueError):
    """No design of the asked size fits the time budget."""


def design(
    kin: tour.StandKinematics,
    sampling: Sampling = Sampling(),
    noise: Noise = Noise(),
    model: JointModel = JointModel(),
    settings: DesignSettings = DesignSettings(),
    budget_s: float | None = None,
    progress: Callable[[str, int, int], None] | None = None,
) -> Assessment:
    """Calibration and validation poses for information, visited in one least-time tour:
    the least criterion × stand time, or with ``budget_s`` the least criterion whose tour
    (moves and sampling, from home) fits the budget."""
    if settings.criterion not in ("i", "d"):
        raise ValueError(f"criterion: expected 'i' or 'd', got {settings.criterion!r}")
    if settings.calibration_poses < 1:
        raise ValueError("a design needs at least one calibration pose")
    if not settings.time_weights:
        raise ValueError("time_weights: give at least one")
    limits = settings.limits
    cand = candidate_poses(kin, settings.step_az_deg, settings.step_inc_deg, settings.step_tf_deg)
    grid = orientation_grid(30.0, 10.0, 45.0)  # the criteria's mean needs no fine grid
    costs = _MoveCosts(cand, kin)

    u_cal = whitened_jacobians(cand, sampling.calibration, noise, model)
    scale = 1.0 / np.sqrt(np.einsum("npr,npr->p", u_cal, u_cal) / len(cand))
    u_cal = u_cal * scale[None, :, None]
    m = None
    if settings.criterion == "i":
        m = criterion_matrix(
            noise, model, settings.targets, limits.azimuth_max_inclination_deg, grid
        )
        m = m / scale[:, None] / scale[None, :]
    directions = (
        frames.gravity_vector(*cand.T),
        frames.field_vector(*cand.T, noise.dip_deg),
    )
    u_val = _validation_problem_rows(cand, noise, limits)
    vscale = 1.0 / np.sqrt(np.maximum(np.einsum("npr,npr->p", u_val, u_val) / len(cand), 1e-300))
    u_val = u_val * vscale[None, :, None]
    m_val = _validation_matrix(noise, limits, grid) / vscale[:, None] / vscale[None, :]

    def attempt(weight: float, label: str) -> tuple[NDArray, list[str], tour.Tour]:
        rng = np.random.default_rng(settings.seed)
        done = [0]
        total = settings.starts * (2 if settings.validation_poses else 1)

        def tick() -> None:
            done[0] += 1
            if progress is not None:
                progress(label, done[0], total)

        cal_problem = _Problem(u_cal, m, np.ones(len(cand), bool), weight, directions)
        empty = _TourState(costs, np.full(len(cand), sampling.dwell_s("calibration")), [])
        cal, _ = _exchange(
            cal_problem, settings.calibration_poses, empty, rng, settings.starts, tick
        )
        chosen = list(cal)
        if settings.validation_poses:
            # no blind direction × time, in the same tour, away from the calibration poses
            dwell = np.full(len(cand), sampling.dwell_s("validation"))
            dwell[cal] = sampling.dwell_s("calibration")
            state = _TourState(costs, dwell, [])
            for c in cal:
                state = state.insert(c)
            far = orientation_distance_deg(cand[:, None, :], cand[None, cal, :]).min(axis=1)
            val_problem = _Problem(u_val, m_val, far >= settings.min_separation_deg, weight)
            val, _ = _exchange(
                val_problem, settings.validation_poses, state, rng, settings.starts, tick
            )
            chosen += val
        roles = ["calibration"] * len(cal) + ["validation"] * (len(chosen) - len(cal))
        poses = cand[chosen]
        return poses, roles, tour.best_order(poses, kin)

    def criterion(poses: NDArray, roles: list[str]) -> float:
        cal = poses[[r == "calibration" for r in roles]]
        info = information(cal, sampling.calibration, noise, model)
        cov, _ = covariance(info)
        if m is None:
            return -float(np.linalg.slogdet(info)[1]) / model.n_params
        return float(np.trace(m_raw @ cov))

    m_raw = None if m is None else m * scale[:, None] * scale[None, :]
    attempts = []
    for weight in settings.time_weights:
        poses, roles, best = attempt(weight, f"time weight {weight:g}")
        total = best.moves_s + sum(sampling.dwell_s(r) for r in roles)
        attempts.append((criterion(poses, roles), total, poses, roles, best))
    if budget_s is None:
        pick = min(attempts, key=lambda a: _log_criterion(a[0], m is None) + np.log(a[1]))
    else:
        fitting = [a for a in attempts if a[1] <= budget_s]
        if not fitting:
            raise BudgetError(
                f"no design of {settings.calibration_poses} + {settings.validation_poses} "
                f"poses fits {budget_s:g} s of stand time (the shortest found takes "
                f"{min(a[1] for a in attempts):.1f} s): ask for fewer poses or fewer samples, "
                "or a longer budget"
            )
        pick = min(fitting, key=lambda a: a[0])
    _, _, poses, roles, best = pick
    order = list(best.order)
    return assess(poses[order], tuple(roles[k] for k in order), kin, sampling, noise, model, limits)


def _log_criterion(value: float, d_optimal: bool) -> float:
    return value if d_optimal else float(np.log(max(value, 1e-300)))
