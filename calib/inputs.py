"""Validation of the arrays the calibrator is given, and the reference vectors of the poses.

Every refusal names the pose (by id and row) and the value that is wrong.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib import frames
from calib.errors import InputDataError, SaturatedReadingError

INTEGER16_LIMIT = 32_767  # the probe's raw outputs are INTEGER16


@dataclass(frozen=True, eq=False)
class Observations:
    """Validated captures: one row per pose."""

    pose_ids: tuple[str, ...]
    poses_deg: NDArray[np.float64]  # (n, 3) azimuth, inclination, toolface (stand read-back)
    acc: NDArray[np.float64]  # (n, 3) raw counts
    mag: NDArray[np.float64]  # (n, 3) raw counts

    def __len__(self) -> int:
        return len(self.pose_ids)

    def where(self, row: int) -> str:
        return f"pose {self.pose_ids[row]!r} (row {row + 1})"

    def rotations(self) -> NDArray[np.float64]:
        """Probe-to-world rotation of each pose, (n, 3, 3)."""
        return frames.rotation_matrix(*self.poses_deg.T)

    def gravity(self) -> NDArray[np.float64]:
        """The ideal accelerometer output of each pose, in g."""
        return frames.gravity_vector(*self.poses_deg.T)

    def field(self, dip_deg: float, total_field: float = 1.0) -> NDArray[np.float64]:
        """The ideal magnetometer output of each pose."""
        return frames.field_vector(*self.poses_deg.T, dip_deg, total_field)


AXES = ("x", "y", "z")


def _array(values: ArrayLike, name: str) -> NDArray[np.float64]:
    try:
        a = np.array(values, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InputDataError(f"{name}: expected numbers ({exc})") from exc
    if a.ndim != 2 or a.shape[1] != 3:
        raise InputDataError(f"{name}: expected an array of shape (n, 3), got {a.shape}")
    return a


def observations(
    poses_deg: ArrayLike,
    acc_raw: ArrayLike,
    mag_raw: ArrayLike,
    pose_ids: Sequence[str] | None = None,
    saturation_counts: float = INTEGER16_LIMIT,
) -> Observations:
    """Check shapes, finiteness and saturation; pose ids default to "1", "2", …"""
    poses = _array(poses_deg, "poses")
    acc = _array(acc_raw, "accelerometer readings")
    mag = _array(mag_raw, "magnetometer readings")
    n = len(poses)
    if len(acc) != n or len(mag) != n:
        raise InputDataError(
            f"{n} poses but {len(acc)} accelerometer and {len(mag)} magnetometer readings"
        )
    ids = tuple(str(i + 1) for i in range(n)) if pose_ids is None else tuple(pose_ids)
    if len(ids) != n:
        raise InputDataError(f"{n} poses but {len(ids)} pose ids")
    obs = Observations(ids, poses, acc, mag)
    columns = (
        (poses, ("azimuth_deg", "inclination_deg", "toolface_deg")),
        (acc, tuple(f"acc_{a}" for a in AXES)),
        (mag, tuple(f"mag_{a}" for a in AXES)),
    )
    for array, names in columns:
        bad = np.argwhere(~np.isfinite(array))
        if len(bad):
            row, col = bad[0]
            raise InputDataError(f"{obs.where(row)}: {names[col]} is {array[row, col]}")
    for array, names in columns[1:]:
        bad = np.argwhere(np.abs(array) >= saturation_counts)
        if len(bad):
            row, col = bad[0]
            raise SaturatedReadingError(
                f"{obs.where(row)}: {names[col]} = {array[row, col]:g} counts is at the "
                f"output limit ±{saturation_counts:g} (saturated): the true value is unknown; "
                f"{len(bad)} reading(s) saturated in all"
            )
    for a in (acc, mag):
        a.setflags(write=False)
    poses.setflags(write=False)
    return obs
