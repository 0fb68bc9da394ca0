"""Whether a pose set determines the joint fit: the refusal of a singular one, naming what
it cannot determine and what the poses lack.

The joint problem is singular when its whitened, column-equilibrated Jacobian has a
condition number above ``MAX_CONDITION_NUMBER`` (a well spread pose set scores 2–5, a
degenerate one 1e15): the parameters of its null space are what the poses cannot
determine. A sensor whose ideal vectors do not spread (their covariance's smallest
eigenvalue under ``MIN_DIRECTION_SPREAD`` of its largest) sees only a plane of the
probe.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from calib.errors import DegenerateGeometryError
from calib.inputs import Observations
from calib.refine import (
    ACC_PARAMS,
    AZIMUTH_ZERO_PARAM,
    DIP_PARAM,
    INCLINATION_ZERO_PARAM,
    MAG_PARAMS,
    N_PARAMS,
    PoseNoise,
    RawModel,
    whitening,
)

MAX_CONDITION_NUMBER = 1e6
MIN_DIRECTION_SPREAD = 1e-3  # of the ideal vectors' covariance (1/3 when spread evenly)

_GROUPS = (
    (ACC_PARAMS, "the accelerometer's calibration"),
    (MAG_PARAMS, "the magnetometer's calibration"),
    (slice(DIP_PARAM, DIP_PARAM + 1), "the dip"),
    (slice(AZIMUTH_ZERO_PARAM, AZIMUTH_ZERO_PARAM + 1), "the stand's azimuth zero"),
    (slice(INCLINATION_ZERO_PARAM, INCLINATION_ZERO_PARAM + 1), "the stand's inclination zero"),
)


def check_identifiable(
    obs: Observations, model: RawModel, theta: NDArray, free: NDArray, total: float
) -> None:
    """Refuse a pose set for which the joint problem is singular, naming what it cannot
    determine (the parameters of its null space) and what the poses lack."""
    n = len(obs)
    jac = model.jacobian(theta)[:, :, free]
    white = whitening(model.covariance(theta, PoseNoise.of(n, 1.0, 1.0)))
    j = (white @ jac).reshape(6 * n, -1)
    norms = np.linalg.norm(j, axis=0)
    jn = j / np.where(norms > 0, norms, 1.0)
    eig, vec = np.linalg.eigh(jn.T @ jn)  # the squares of J's singular values, ascending
    sv, vt = np.sqrt(np.clip(eig[::-1], 0.0, None)), vec[:, ::-1].T
    null = np.flatnonzero(sv < sv[0] / MAX_CONDITION_NUMBER)
    if not len(null) and np.all(norms > 0):
        return
    weight = np.zeros(N_PARAMS)
    weight[free] = np.max(np.abs(vt[null]), axis=0) if len(null) else 0.0
    weight[np.flatnonzero(free)[norms == 0]] = 1.0
    names = [words for group, words in _GROUPS if np.max(weight[group]) > 0.1]
    what = " and ".join([", ".join(names[:-1]), names[-1]] if len(names) > 1 else names)
    raise degenerate(obs, total, what or "the calibration")


def degenerate(obs: Observations, total: float, what: str | None) -> DegenerateGeometryError:
    """The refusal of a singular pose set: ``what`` it cannot determine (None: the sensor
    whose ideal vectors do not spread) and what the poses lack."""
    model = RawModel.for_poses(obs.poses_deg, total)
    g, b = model.vectors(RawModel.pack(np.eye(3), np.zeros(3), np.eye(3), np.zeros(3), 60.0))
    if what is None:
        what = (
            "the accelerometer's calibration"
            if spread(g) < MIN_DIRECTION_SPREAD
            else "the magnetometer's calibration"
        )
    if spread(g) < MIN_DIRECTION_SPREAD:
        hint = (
            "the poses turn gravity through one plane of the probe only (e.g. all at one "
            "toolface, one inclination, or toolfaces 180° apart): add poses at other "
            "toolfaces and inclinations"
        )
    elif spread(b) < MIN_DIRECTION_SPREAD:
        hint = (
            "the poses turn the magnetic field through one plane of the probe only: add "
            "poses at other azimuths"
        )
    else:
        hint = "add poses at other azimuths, inclinations and toolfaces"
    return DegenerateGeometryError(f"the poses do not determine {what}: {hint}")


def spread(v: NDArray) -> float:
    eig = np.linalg.eigvalsh(np.cov(v, rowvar=False, bias=True))
    return float(eig[0] / max(eig[-1], 1e-300))
