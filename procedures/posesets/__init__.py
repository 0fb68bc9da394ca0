"""Pose sets: the orientations a procedure moves the probe through, as data files.

``load_pose_set("default")`` loads ``procedures/posesets/default.toml``;
``load_pose_set("path/to/mine.toml")`` loads any file; ``load_pose_set(x, "validation")``
only the poses of that role. Anything malformed is refused with an error that names the
file, the pose and the key; nothing is guessed.

The format (``rig-poseset/1``, TOML):

- ``name`` (text; default: the file name without ``.toml``), ``description`` (text);
- ``poses``: an array of tables in the order the stand visits them, each with ``id``
  (text, unique in the file), ``azimuth_deg`` (−360 … 360, taken modulo 360),
  ``inclination_deg`` (−90 … 90, positive: tool axis up), ``toolface_deg`` (−360 … 360)
  and, optionally, ``role`` (``"calibration"`` or ``"validation"``): a file whose poses
  have roles holds both sets of one EOL in the order of its one tour; then every pose
  needs a role. A file without roles is one set, for whichever role names it;
- ``[design]``, optional, what the set was designed for (``rig posesets design`` writes
  it, ``rig posesets show`` uses it): ``samples = { calibration = N, validation = M }``
  (samples per pose) and ``sample_rate_hz``.

Unknown keys are refused, so a typo cannot silently drop a value. Whether the stand can
reach each pose is checked against the stand itself when a procedure runs.
"""

from __future__ import annotations

import dataclasses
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
_TOP_KEYS = ("name", "description", "poses", "design")
_POSE_KEYS = ("id", "azimuth_deg", "inclination_deg", "toolface_deg")
_OPTIONAL_POSE_KEYS = ("role",)
ROLES = ("calibration", "validation")
_DESIGN_KEYS = ("samples", "sample_rate_hz")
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
    roles: tuple[str, ...] | None = None  # per pose, when the file holds both sets
    samples: Mapping[str, int] | None = None  # [design] samples per pose, by role
    sample_rate_hz: float | None = None  # [design]

    def __len__(self) -> int:
        return len(self.poses)

    def __iter__(self) -> Iterator[tuple[str, Pose]]:
        return iter(self.poses)

    @property
    def ids(self) -> tuple[str, ...]:
        return tuple(pid for pid, _ in self.poses)

    def role(self, role: str) -> PoseSet:
        """The poses of one role, in visiting order (all of them if the file has no roles)."""
        if role not in ROLES:
            raise ValueError(f"role: expected one of {ROLES}, got {role!r}")
        if self.roles is None:
            return self
        poses = tuple(p for p, r in zip(self.poses, self.roles, strict=True) if r == role)
        if not poses:
            raise PoseSetError(f"{self.source}: no {role} poses (every pose has another role)")
        return dataclasses.replace(self, poses=poses, roles=None)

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


def load_pose_set(name_or_path: str | Path, role: str | None = None) -> PoseSet:
    """A shipped pose set by name, or a pose-set file by path; with ``role``, only the
    poses of that role."""
    pose_set = _load(name_or_path)
    return pose_set if role is None else pose_set.role(role)


def _load(name_or_path: str | Path) -> PoseSet:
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
    roles: list[str | None] = []
    seen: dict[str, int] = {}
    for index, entry in enumerate(raw):
        where = f"{source}: poses[{index}]"
        if not isinstance(entry, Mapping):
            raise PoseSetError(f"{where}: expected a table with {', '.join(_POSE_KEYS)}")
        if "id" in entry and isinstance(entry["id"], str):
            where += f" (id {entry['id']!r})"
        for key in entry:
            if key not in _POSE_KEYS + _OPTIONAL_POSE_KEYS:
                known = ", ".join(_POSE_KEYS + _OPTIONAL_POSE_KEYS)
                raise PoseSetError(f"{where}: {key}: unknown key (expected one of: {known})")
        for key in _POSE_KEYS:
            if key not in entry:
                raise PoseSetError(f"{where}: {key}: missing")
        pid = _text(entry["id"], where, "id")
        if pid in seen:
            raise PoseSetError(f"{where}: id: duplicate of poses[{seen[pid]}]")
        seen[pid] = index
        values = [_angle(entry[key], where, key) for key in _POSE_KEYS[1:]]
        poses.append((pid, Pose(*values)))
        role = entry.get("role")
        if role is not None and role not in ROLES:
            raise PoseSetError(
                f"{where}: role: expected one of {', '.join(map(repr, ROLES))}, got {role!r}"
            )
        if index and (role is None) != (roles[0] is None):
            first = "has a role" if roles[0] is not None else "has none"
            raise PoseSetError(
                f"{where}: role: {'missing' if role is None else 'given'}, but poses[0] "
                f"{first} (give every pose a role, or none)"
            )
        roles.append(role)
    samples, rate = _design(doc.get("design", {}), f"{source}: design")
    return PoseSet(
        name,
        description,
        tuple(poses),
        source,
        None if roles[0] is None else tuple(r for r in roles if r is not None),
        samples,
        rate,
    )


def _design(value: Any, where: str) -> tuple[dict[str, int] | None, float | None]:
    if not isinstance(value, Mapping):
        raise PoseSetError(f"{where}: expected a table")
    for key in value:
        if key not in _DESIGN_KEYS:
            raise PoseSetError(
                f"{where}.{key}: unknown key (expected one of: {', '.join(_DESIGN_KEYS)})"
            )
    samples = value.get("samples")
    if samples is not None:
        if not isinstance(samples, Mapping) or not samples:
            raise PoseSetError(f"{where}.samples: expected a table of samples per role")
        for role, n in samples.items():
            if role not in ROLES:
                raise PoseSetError(
                    f"{where}.samples.{role}: unknown role (expected one of: {', '.join(ROLES)})"
                )
            if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= 100_000:
                raise PoseSetError(
                    f"{where}.samples.{role}: expected a whole number in 1 … 100000, got {n!r}"
                )
        samples = dict(samples)
    rate = value.get("sample_rate_hz")
    if rate is not None and (
        isinstance(rate, bool)
        or not isinstance(rate, int | float)
        or not math.isfinite(rate)
        or not 0 < rate <= 100_000
    ):
        raise PoseSetError(f"{where}.sample_rate_hz: expected a number in 0 … 100000, got {rate!r}")
    return samples, None if rate is None else float(rate)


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
