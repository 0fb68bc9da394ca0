"""The stand's geometry: how its three axes really sit, and what that does to a pose.

An ideal stand turns the probe by ``R = Rz(A) · Ry(I) · Rx(T)`` (calib.frames). A real one
has small rotations between successive axes and encoders whose scale is slightly off:

``R = Rz(A·(1+k_A) + a₀) · J₁ · Ry(I·(1+k_I) + i₀) · J₂ · Rx(T·(1+k_T))``

- ``J₁`` between the azimuth and the inclination axis: its component about x leans the
  inclination axis out of the horizontal plane (the two axes are not perpendicular); its
  component about z only turns the inclination axis within that plane, which is the
  azimuth zero ``a₀`` exactly; its component about y is the inclination zero ``i₀``;
- ``J₂`` between the inclination and the toolface axis: its component about z leans the
  toolface axis towards the inclination axis (not perpendicular); about y it is the
  inclination zero again, about x the toolface zero (a rotation about the tool axis common
  to both sensors: their misalignment, as the seat is);
- ``k_A``, ``k_I``, ``k_T``: each encoder's scale error, on the angle the stand reads back
  (continuous axes as read, 0 … 360°).

So the geometry that is not a zero offset is five numbers (``StandGeometry``): the
inclination axis' tilt about x, the toolface axis' tilt about z, and the three scale
errors. Each leaves a pattern over the axes' angles that no fixed rotation of the probe
(its own misalignment, the seat) and no zero offset can make: a probe's captures see them
when its poses spread over the axes (calib.refine estimates them), a master probe on a
pose set designed for it determines them well (`rig qualify`).

The model is exact: ``rotation`` is what the simulator turns its probe by.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib import frames
from calib.errors import InputDataError

# the parameters' names, in the order of ``StandGeometry.vector`` (radians; fractions)
NAMES = (
    "inclination_axis_tilt",
    "toolface_axis_tilt",
    "azimuth_scale",
    "inclination_scale",
    "toolface_scale",
)
N_GEOMETRY = len(NAMES)
AXES = ("azimuth", "inclination", "toolface")
MAX_TILT_DEG = 5.0  # a document claiming more is not a stand's geometry
MAX_SCALE_PPM = 1e5


@dataclass(frozen=True)
class StandGeometry:
    """The stand's geometry beyond its zero offsets (see the module's docstring)."""

    inclination_axis_tilt_deg: float = 0.0  # J₁ about x
    toolface_axis_tilt_deg: float = 0.0  # J₂ about z
    encoder_scale_ppm: tuple[float, float, float] = (0.0, 0.0, 0.0)  # azimuth, inc, toolface

    def vector(self) -> NDArray[np.float64]:
        """The five parameters as calib.refine holds them: radians, then fractions."""
        return np.array([
            np.radians(self.inclination_axis_tilt_deg),
            np.radians(self.toolface_axis_tilt_deg),
            *(1e-6 * np.asarray(self.encoder_scale_ppm, float)),
        ])

    @classmethod
    def of_vector(cls, v: ArrayLike) -> StandGeometry:
        x = np.asarray(v, float)
        return cls(
            float(np.degrees(x[0])),
            float(np.degrees(x[1])),
            tuple(float(s) for s in 1e6 * x[2:5]),  # type: ignore[arg-type]
        )

    @property
    def ideal(self) -> bool:
        return not np.any(self.vector())

    def to_dict(self) -> dict[str, Any]:
        return {
            "inclination_axis_tilt_deg": self.inclination_axis_tilt_deg,
            "toolface_axis_tilt_deg": self.toolface_axis_tilt_deg,
            "encoder_scale_ppm": dict(zip(AXES, self.encoder_scale_ppm, strict=True)),
        }

    @classmethod
    def from_dict(cls, doc: Any, where: str = "geometry") -> StandGeometry:
        """From ``to_dict``'s form, checked (``InputDataError`` naming the key)."""
        if not isinstance(doc, Mapping):
            raise InputDataError(f"{where}: expected an object")

        def number(value: Any, key: str, limit: float) -> float:
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise InputDataError(f"{where}.{key}: expected a number, got {value!r}")
            if not (np.isfinite(value) and abs(value) <= limit):
                raise InputDataError(f"{where}.{key}: {value!r} is outside ±{limit:g}")
            return float(value)

        scale = doc.get("encoder_scale_ppm", {})
        if not isinstance(scale, Mapping):
            raise InputDataError(f"{where}.encoder_scale_ppm: expected an object")
        return cls(
            number(doc.get("inclination_axis_tilt_deg", 0.0), "inclination_axis_tilt_deg",
                   MAX_TILT_DEG),
            number(doc.get("toolface_axis_tilt_deg", 0.0), "toolface_axis_tilt_deg",
                   MAX_TILT_DEG),
            tuple(number(scale.get(a, 0.0), f"encoder_scale_ppm.{a}", MAX_SCALE_PPM)
                  for a in AXES),  # type: ignore[arg-type]
        )


IDEAL = StandGeometry()


def rotation(
    poses_deg: ArrayLike,
    geometry: StandGeometry | ArrayLike = IDEAL,
    azimuth_zero_deg: float = 0.0,
    inclination_zero_deg: float = 0.0,
) -> NDArray[np.float64]:
    """The probe-to-world rotations (n, 3, 3) of a stand with this geometry and zero
    offsets at read-back poses (n, 3) (the seat aside)."""
    p = np.radians(np.asarray(poses_deg, float))
    g = geometry.vector() if isinstance(geometry, StandGeometry) else np.asarray(geometry, float)
    rz, j1, ry, j2, rx = _factors(p, g, np.radians(azimuth_zero_deg),
                                  np.radians(inclination_zero_deg))
    return rz @ j1 @ ry @ j2 @ rx


def _factors(poses_rad: NDArray, g: NDArray, a0: float, i0: float) -> tuple[NDArray, ...]:
    """R's five factors (Rz, J₁, Ry, J₂, Rx) at read-back poses (radians)."""
    a, i, t = poses_rad.T
    rz = frames.rot_z(a * (1.0 + g[2]) + a0)
    j1 = frames.rot_x(g[0])
    ry = frames.rot_y(i * (1.0 + g[3]) + i0)
    j2 = frames.rot_z(g[1])
    rx = frames.rot_x(t * (1.0 + g[4]))
    return rz, j1, ry, j2, rx


_KX, _KY, _KZ = (
    np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]),
    np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 0.0], [-1.0, 0.0, 0.0]]),
    np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]]),
)


def rotation_derivatives(
    poses_rad: NDArray, g: NDArray, a0: float, i0: float
) -> tuple[NDArray, NDArray]:
    """R (n, 3, 3) and its derivatives (n, 5, 3, 3) by the effective azimuth, inclination
    and toolface angles (the zero offsets and the true angles of a move), then by the
    inclination axis' and the toolface axis' tilts. The scale errors' derivatives are the
    angles' times the read-back angle."""
    rz, j1, ry, j2, rx = _factors(poses_rad, g, a0, i0)
    # a rotation commutes with its own generator (Rz·Kz = Kz·Rz, J₁ = Rx(·) with Kx,
    # J₂ = Rz(·) with Kz), so every derivative is R's two halves about one generator:
    # 13 products of (n, 3, 3) where the chains written out took 23 (a fit asks ~30 times)
    left = rz @ j1
    head, tail = left @ ry, j2 @ rx
    inner = ry @ tail
    r = head @ tail
    d = np.stack([
        _KZ @ r,  # Rz·Kz·J₁·Ry·J₂·Rx
        head @ _KY @ tail,  # Rz·J₁·Ry·Ky·J₂·Rx
        r @ _KX,
        left @ _KX @ inner,  # Rz·J₁·Kx·Ry·J₂·Rx
        head @ _KZ @ tail,  # Rz·J₁·Ry·J₂·Kz·Rx
    ], axis=1)
    return r, d
