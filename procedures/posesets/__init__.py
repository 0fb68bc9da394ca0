"""Pose sets: the orientations a procedure moves the probe through, as data files.

``load_pose_set("calibration")`` loads ``procedures/posesets/calibration.toml``;
``load_pose_set("path/to/mine.toml")`` loads any file. The format is described in the
header of ``calibration.toml``. Anything malformed is refused with an error that names
the file, the pose and the key; nothing is guessed.
"""

from __future__ import annotations

import math
import re
import tomllib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from calib.frames import Pose
from rig.errors import BadInput

_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")
_TOP_KEYS = ("name", "description", "poses")
_POSE_KEYS = ("id", "azimuth_deg", "inclination_deg", "toolface_deg")
_RANGES = {
    "azimuth_deg": (-360.0, 360.0),
    "inclination_deg": (-90.0, 90.0),
    "toolface_deg": (-360.0, 360.0),
}


class PoseSetError(BadInput):
    """A pose set that cannot be loaded, naming the file, the pose and the key."""


@dataclass(frozen=True)
class PoseSet:
    name: str
    description: str
    poses: tuple[tuple[str, Pose], ...]  # (id, pose) in visiting order
    source: str  # the file it came from

    def __len__(self) -> int:
        return len(self.poses)

    def __iter__(self) -> Iterator[tuple[str, Pose]]:
        return iter(self.poses)

    @property
    def ids(self) -> tuple[str, ...]:
        return tuple(pid for pid, _ in self.poses)

    def as_array(self) -> NDArray[np.float64]:
        """(n, 3): azimuth, inclination, toolface in degrees (calib's ``poses_deg``)."""
        return np.array(
            [(p.azimuth_deg, p.inclination_deg, p.toolface_deg) for _, p in self.poses],
            dtype=float,
        ).reshape(-1, 3)


def available_pose_sets() -> tuple[str, ...]:
    """Names of the pose sets shipped in this package."""
    here = resources.files(__name__)
    return tuple(sorted(p.name[:-5] for p in here.iterdir() if p.name.endswith(".toml")))


def load_pose_set(name_or_path: str | Path) -> PoseSet:
    """A shipped pose set by name, or a pose-set file by path."""
    text_or_path = str(name_or_path)
    if isinstance(name_or_path, Path) or "/" in text_or_path or text_or_path.endswith(".toml"):
        path = Path(name_or_path)
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise PoseSetError(f"{path}: cannot read the pose set ({exc.strerror})") from exc
        except UnicodeDecodeError as exc:
            raise PoseSetError(f"{path}: not a UTF-8 text file ({exc.reason})") from exc
        return parse_pose_set(text, str(path), default_name=path.stem)
    if not _NAME.fullmatch(text_or_path):
        raise PoseSetError(f"pose set {text_or_path!r}: not a pose-set name or a .toml path")
    resource = resources.files(__name__) / f"{text_or_path}.toml"
    if not resource.is_file():
        known = ", ".join(available_pose_sets()) or "none"
        raise PoseSetError(
            f"pose set {text_or_path!r}: no such pose set (available: {known}; or give a "
            "path to a .toml file)"
        )
    return parse_pose_set(resource.read_text(encoding="utf-8"), str(resource), text_or_path)


def parse_pose_set(text: str, source: str, default_name: str) -> PoseSet:
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise PoseSetError(f"{source}: not valid TOML: {exc}") from exc
    for key in doc:
        if key not in _TOP_KEYS:
            raise PoseSetError(
                f"{source}: {key}: unknown key (expected one of: {', '.join(_TOP_KEYS)})"
            )
    name = _text(doc.get("name", default_name), source, "name")
    description = _text(doc.get("description", ""), source, "description", allow_empty=True)
    raw = doc.get("poses")
    if not isinstance(raw, list) or not raw:
        raise PoseSetError(f"{source}: poses: expected a non-empty array of pose tables")
    poses: list[tuple[str, Pose]] = []
    seen: dict[str, int] = {}
    for index, entry in enumerate(raw):
        where = f"{source}: poses[{index}]"
        if not isinstance(entry, Mapping):
            raise PoseSetError(f"{where}: expected a table with {', '.join(_POSE_KEYS)}")
        if "id" in entry and isinstance(entry["id"], str):
            where += f" (id {entry['id']!r})"
        for key in entry:
            if key not in _POSE_KEYS:
                raise PoseSetError(
                    f"{where}: {key}: unknown key (expected one of: {', '.join(_POSE_KEYS)})"
                )
        for key in _POSE_KEYS:
            if key not in entry:
                raise PoseSetError(f"{where}: {key}: missing")
        pid = _text(entry["id"], where, "id")
        if pid in seen:
            raise PoseSetError(f"{where}: id: duplicate of poses[{seen[pid]}]")
        seen[pid] = index
        values = [_angle(entry[key], where, key) for key in _POSE_KEYS[1:]]
        poses.append((pid, Pose(*values)))
    return PoseSet(name, description, tuple(poses), source)


def _text(value: Any, where: str, key: str, allow_empty: bool = False) -> str:
    if not isinstance(value, str) or (not allow_empty and not value.strip()):
        wanted = "text" if allow_empty else "non-empty text"
        raise PoseSetError(f"{where}: {key}: expected {wanted}, got {value!r}")
    return value


def _angle(value: Any, where: str, key: str) -> float:
    lo, hi = _RANGES[key]
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise PoseSetError(f"{where}: {key}: expected a number, got {value!r}")
    if not math.isfinite(value) or not lo <= value <= hi:
        raise PoseSetError(f"{where}: {key}: expected a number in {lo:g} … {hi:g}, got {value}")
    return float(value)
