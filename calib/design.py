"""Pose-set design: which poses to calibrate and validate on, in one least-time tour.

Calibration poses are chosen from a grid of candidates within the stand's travel by an
exchange algorithm (Fedorov): each pose in turn is swapped for the candidate that improves
the criterion most, until no swap helps, from several random starts. The criterion is
I-optimal (the mean Cramér–Rao variance of INC and AZ over the orientation space, each
against its accuracy target: ``calib.information``) or D-optimal (−log det of the
information), multiplied by the tour time of the set (``calib.tour``): variance × time is
indifferent to how many poses there are, so it trades information against stand time at
the rate that adding poses would. Each swap is scored with rank-6 (Woodbury) updates over
all candidates at once, and with the time of inserting the candidate into the current
tour. Validation poses are chosen with the same exchange on the validation criterion of
``calib.blind``, away from the calibration poses; ``assess`` reports what a set gives.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib import ellipsoid, frames, tour
from calib.blind import (
    BlindReport,
    blind_directions,
    validation_matrix,
    validation_problem_rows,
)
from calib.information import (
    DEFAULT_LIMITS,
    CramerRao,
    JointModel,
    Noise,
    Targets,
    covariance,
    crb,
    criterion_matrix,
    information,
    orientation_distance_deg,
    weighted_grid,
    whitened_jacobians,
)
from calib.qc import Limits

_RIDGE = 1e-9  # on the equilibrated information: keeps a start set invertible, else nothing


def candidate_poses(
    kin: tour.StandKinematics,
    step_az_deg: float = 30.0,
    step_inc_deg: float = 15.0,
    step_tf_deg: float = 30.0,
) -> NDArray[np.float64]:
    """Candidate poses on a grid, within the stand's travel; at ±90° inclination, where
    only azimuth − toolface matters, one per distinct orientation."""
    grid = frames.orientation_grid(step_az_deg, step_inc_deg, step_tf_deg)
    grid = grid[kin.reachable(grid)]
    vertical = np.abs(np.abs(grid[:, 1]) - 90.0) < 1e-9
    keep = ~vertical | (grid[:, 2] == 0.0)
    return grid[keep]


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
    grid = weighted_grid(30.0, 10.0, 45.0)  # the criteria's mean needs no fine grid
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
    u_val = validation_problem_rows(cand, noise, limits)
    vscale = 1.0 / np.sqrt(np.maximum(np.einsum("npr,npr->p", u_val, u_val) / len(cand), 1e-300))
    u_val = u_val * vscale[None, :, None]
    m_val = validation_matrix(noise, limits, grid) / vscale[:, None] / vscale[None, :]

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


def choose(
    u: NDArray,
    m: NDArray | None,
    candidates: NDArray,
    kin: tour.StandKinematics,
    size: int,
    dwell_s: float,
    *,
    time_weights: tuple[float, ...] = DesignSettings.time_weights,
    starts: int = 12,
    seed: int = 0,
    budget_s: float | None = None,
) -> tuple[NDArray[np.intp], tour.Tour]:
    """``size`` of the ``candidates`` for any model's information — ``u`` (N, p, r) per
    candidate, its information ``UUᵀ`` — by the exchange ``design`` uses: the least
    criterion (``trace(m·Cov)``; ``m`` None: D-optimal) × stand time, or within ``budget_s``
    the least criterion whose tour fits. Their indices in the least-time visiting order
    from home, and that tour."""
    scale = 1.0 / np.sqrt(np.maximum(np.einsum("npr,npr->p", u, u) / len(candidates), 1e-300))
    scaled_m = None if m is None else m / scale[:, None] / scale[None, :]
    costs = _MoveCosts(candidates, kin)
    attempts = []
    for weight in time_weights:
        problem = _Problem(u * scale[None, :, None], scaled_m, np.ones(len(candidates), bool),
                           weight)
        empty = _TourState(costs, np.full(len(candidates), dwell_s), [])
        chosen, _ = _exchange(problem, size, empty, np.random.default_rng(seed), starts)
        best = tour.best_order(candidates[chosen], kin)
        cov, _ = covariance(sum(u[c] @ u[c].T for c in chosen))
        value = (float(np.linalg.slogdet(cov)[1]) / len(cov) if m is None
                 else float(np.trace(m @ cov)))
        attempts.append((value, best.moves_s + size * dwell_s, chosen, best))
    if budget_s is None:
        pick = min(attempts, key=lambda a: _log_criterion(a[0], m is None) + np.log(a[1]))
    else:
        fitting = [a for a in attempts if a[1] <= budget_s]
        if not fitting:
            raise BudgetError(
                f"no set of {size} poses fits {budget_s:g} s of stand time (the shortest "
                f"found takes {min(a[1] for a in attempts):.1f} s): ask for fewer poses or "
                "fewer samples, or a longer budget"
            )
        pick = min(fitting, key=lambda a: a[0])
    _, _, chosen, best = pick
    return np.array([chosen[k] for k in best.order], dtype=np.intp), best


def _log_criterion(value: float, d_optimal: bool) -> float:
    return value if d_optimal else float(np.log(max(value, 1e-300)))
