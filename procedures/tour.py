"""The tour of a run: the poses the stand visits, in the order it visits them, each with its
role, so that an EOL captures its calibration and its validation poses in one visit of the
stand (the verdict on the validation poses still comes after the fit).

A tour is a plain tuple of ``Stop(role, pose_id, pose)``. A pose-set file that holds both
roles (``rig posesets design`` makes them) is one tour already: ``file_tour`` keeps its
order, run forwards or backwards, whichever starts nearer to where the stand is (a tour
costs the same either way; the next run then starts where the last one ended).
``plan_tour`` orders the poses of separate sets for little stand time with the stand's own
kinematics (``calib.tour``: the nearest-neighbour order improved by 2-opt and Or-opt
moves, a few hundredths of a second for 40 poses), starting where the stand is.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from calib import tour
from calib.frames import Pose
from procedures.posesets import PoseSet

CALIBRATION, VALIDATION = "calibration", "validation"
ROLES = (CALIBRATION, VALIDATION)


@dataclass(frozen=True)
class Stop:
    role: str  # CALIBRATION or VALIDATION
    pose_id: str
    pose: Pose


def pose_array(poses: list[Pose] | tuple[Pose, ...]) -> np.ndarray:
    """(n, 3) azimuth, inclination, toolface in degrees (calib's ``poses_deg``)."""
    return np.array(
        [(p.azimuth_deg, p.inclination_deg, p.toolface_deg) for p in poses], dtype=float
    ).reshape(-1, 3)


def plan_tour(
    sets: Mapping[str, PoseSet], kin: tour.StandKinematics, start: Pose
) -> tuple[Stop, ...]:
    """Every pose of ``sets`` (role → pose set) in one visiting order from ``start``."""
    stops = [Stop(role, pid, pose) for role, pose_set in sets.items() for pid, pose in pose_set]
    if len(stops) < 2:
        return tuple(stops)
    cost = tour.cost_matrix(pose_array([s.pose for s in stops]), kin, pose_array([start])[0])
    return tuple(stops[k] for k in tour.improve_order(cost))


def file_tour(
    pose_set: PoseSet, roles: tuple[str, ...], kin: tour.StandKinematics, start: Pose
) -> tuple[Stop, ...]:
    """The tour of a pose-set file with roles (its poses of ``roles`` in its order)."""
    assert pose_set.roles is not None
    stops = [
        Stop(role, pid, pose)
        for (pid, pose), role in zip(pose_set.poses, pose_set.roles, strict=True)
        if role in roles
    ]
    if len(stops) < 2:
        return tuple(stops)
    ends = pose_array([stops[0].pose, stops[-1].pose])
    first, last = tour.move_time_s(pose_array([start])[0], ends, kin)
    return tuple(stops if first <= last else reversed(stops))
