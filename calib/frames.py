"""Frames and angle formulas shared by the whole station (DESIGN.md, "Conventions").

World frame NED (x magnetic north, y east, z down). Probe frame: x along the tool axis,
z down when the probe lies level at toolface 0. A pose is (azimuth A, inclination I,
toolface T) in degrees with probe-to-world rotation ``R = Rz(A) · Ry(I) · Rx(T)``;
positive inclination points the tool axis up.

Every function is vectorised: angles may be scalars or arrays of any (broadcastable)
shape, vectors are arrays whose last axis has length 3.

Undefined angles: when gravity lies along the tool axis (|I| = 90°) the toolface and the
azimuth have no meaning; the functions below return NaN for both whenever the cross-axis
gravity √(Gy²+Gz²) is below ``VERTICAL_TOLERANCE`` × |G| (i.e. within about 6e-8° of
vertical). Callers that check azimuth use a much wider bound (``qc``, default 80°).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

VERTICAL_TOLERANCE = 1e-9


@dataclass(frozen=True)
class Pose:
    """One orientation of the probe, in degrees, as the stand's axes define it."""

    azimuth_deg: float
    inclination_deg: float
    toolface_deg: float

    def __str__(self) -> str:
        return (
            f"AZ {self.azimuth_deg:.3f}° INC {self.inclination_deg:.3f}° "
            f"TF {self.toolface_deg:.3f}°"
        )


class Attitude(NamedTuple):
    """Angles computed from sensor vectors (arrays or floats, degrees)."""

    azimuth_deg: NDArray[np.float64]
    inclination_deg: NDArray[np.float64]
    toolface_deg: NDArray[np.float64]


def _plane_rotation(angle_rad: ArrayLike, i: int, j: int) -> NDArray[np.float64]:
    """Rotations (..., 3, 3) by ``angle_rad`` in the plane of axes i → j, the third axis
    fixed (filled in place: the simulated probe asks for one at every sample)."""
    a = np.asarray(angle_rad, dtype=float)
    c, s = np.cos(a), np.sin(a)
    out = np.zeros((*a.shape, 3, 3))
    k = 3 - i - j
    out[..., k, k] = 1.0
    out[..., i, i] = c
    out[..., j, j] = c
    out[..., i, j] = -s
    out[..., j, i] = s
    return out


def rot_x(angle_rad: ArrayLike) -> NDArray[np.float64]:
    return _plane_rotation(angle_rad, 1, 2)


def rot_y(angle_rad: ArrayLike) -> NDArray[np.float64]:
    return _plane_rotation(angle_rad, 2, 0)


def rot_z(angle_rad: ArrayLike) -> NDArray[np.float64]:
    return _plane_rotation(angle_rad, 0, 1)


def rotation_matrix(
    azimuth_deg: ArrayLike, inclination_deg: ArrayLike, toolface_deg: ArrayLike
) -> NDArray[np.float64]:
    """Probe-to-world rotation ``Rz(A)·Ry(I)·Rx(T)``, shape (..., 3, 3)."""
    a, i, t = np.broadcast_arrays(
        np.radians(azimuth_deg), np.radians(inclination_deg), np.radians(toolface_deg)
    )
    return rot_z(a) @ rot_y(i) @ rot_x(t)


def rotvec_matrix(rotvec: ArrayLike) -> NDArray[np.float64]:
    """Rotation vectors (..., 3) in radians (axis × angle) as matrices (..., 3, 3):
    Rodrigues' formula, with its series below 1e-4 rad where sin θ/θ and (1 − cos θ)/θ²
    lose digits. (scipy's Rotation does the same, at the cost of loading scipy.spatial
    into every command.)"""
    v = np.asarray(rotvec, float)
    if v.shape == (3,):  # one vector (stage 2 asks at every residual): in plain floats
        return _rotvec_matrix_one(float(v[0]), float(v[1]), float(v[2]))
    theta2 = np.sum(v * v, axis=-1)
    theta = np.sqrt(theta2)
    small = theta < 1e-4
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta2 / 24.0, (1.0 - np.cos(safe)) / np.where(small, 1.0, theta2))
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    zero = np.zeros_like(x)
    k = np.stack([zero, -z, y, z, zero, -x, -y, x, zero], axis=-1).reshape((*v.shape, 3))
    return np.eye(3) + a[..., None, None] * k + b[..., None, None] * (k @ k)


def _rotvec_matrix_one(x: float, y: float, z: float) -> NDArray[np.float64]:
    """``rotvec_matrix`` of one rotation vector: the same formula and series, without the
    array machinery (a twentieth of the time for a single 3×3)."""
    theta2 = x * x + y * y + z * z
    if theta2 < 1e-8:  # θ < 1e-4
        a, b = 1.0 - theta2 / 6.0, 0.5 - theta2 / 24.0
    else:
        theta = math.sqrt(theta2)
        a, b = math.sin(theta) / theta, (1.0 - math.cos(theta)) / theta2
    xx, yy, zz, xy, xz, yz = x * x, y * y, z * z, x * y, x * z, y * z
    # I + a·K + b·K² with K = [v]×, K² = v·vᵀ − θ²·I
    return np.array([
        [1.0 - b * (yy + zz), b * xy - a * z, b * xz + a * y],
        [b * xy + a * z, 1.0 - b * (xx + zz), b * yz - a * x],
        [b * xz - a * y, b * yz + a * x, 1.0 - b * (xx + yy)],
    ])


def matrix_rotvec(matrix: ArrayLike) -> NDArray[np.float64]:
    """The rotation vector (3,) in radians of a rotation matrix (3, 3), angle in [0, π]:
    through its unit quaternion (Shepperd's choice of the largest component, exact near
    0 and π alike)."""
    m = np.asarray(matrix, float)
    tr = np.trace(m)
    options = (tr, m[0, 0], m[1, 1], m[2, 2])
    i = int(np.argmax(options))
    if i == 0:
        w = 0.5 * np.sqrt(1.0 + tr)
        q = np.array([w, (m[2, 1] - m[1, 2]) / (4 * w), (m[0, 2] - m[2, 0]) / (4 * w),
                      (m[1, 0] - m[0, 1]) / (4 * w)])
    else:
        j, k = (i % 3) + 1, ((i + 1) % 3) + 1  # the other two axes, cyclic (1-based)
        a, b, c = i - 1, j - 1, k - 1
        qa = 0.5 * np.sqrt(1.0 + 2.0 * m[a, a] - tr)
        q = np.empty(4)
        q[0] = (m[c, b] - m[b, c]) / (4 * qa)
        q[i], q[j], q[k] = qa, (m[b, a] + m[a, b]) / (4 * qa), (m[c, a] + m[a, c]) / (4 * qa)
    if q[0] < 0:  # the same rotation; this sign gives the angle in [0, π]
        q = -q
    vec = q[1:]
    norm = float(np.linalg.norm(vec))
    if norm < 1e-12:
        return 2.0 * vec / q[0]  # the small-angle limit of 2·atan2(|v|, w)·v/|v|
    return 2.0 * np.arctan2(norm, q[0]) * vec / norm


def orientation_grid(
    step_az_deg: float,
    step_inc_deg: float,
    step_tf_deg: float,
    *,
    max_inclination_deg: float = 90.0,
    az_offset_deg: float = 0.0,
    tf_offset_deg: float = 0.0,
) -> NDArray[np.float64]:
    """(n, 3) poses on a grid over the orientation space: azimuth and toolface every step
    from their offsets, inclination every step from −max to +max inclusive."""
    a, i, t = np.meshgrid(
        np.arange(az_offset_deg, 360.0, step_az_deg),
        np.linspace(
            -max_inclination_deg,
            max_inclination_deg,
            round(2 * max_inclination_deg / step_inc_deg) + 1,
        ),
        np.arange(tf_offset_deg, 360.0, step_tf_deg),
        indexing="ij",
    )
    return np.column_stack([a.ravel(), i.ravel(), t.ravel()])


def reference_field(dip_deg: ArrayLike, total_field: ArrayLike = 1.0) -> NDArray[np.float64]:
    """Earth field in the world frame: ``(cos D, 0, sin D)·F`` (dip positive down)."""
    d = np.radians(np.asarray(dip_deg, dtype=float))
    f = np.asarray(total_field, dtype=float)
    return np.stack([np.cos(d) * f, np.zeros_like(d * f), np.sin(d) * f], -1)


def gravity_vector(
    azimuth_deg: ArrayLike, inclination_deg: ArrayLike, toolface_deg: ArrayLike
) -> NDArray[np.float64]:
    """Ideal accelerometer output in the probe frame, ``G = Rᵀ·(0,0,1)``, in g."""
    r = rotation_matrix(azimuth_deg, inclination_deg, toolface_deg)
    return r[..., 2, :]  # row 2 of R is the third column of Rᵀ


def field_vector(
    azimuth_deg: ArrayLike,
    inclination_deg: ArrayLike,
    toolface_deg: ArrayLike,
    dip_deg: ArrayLike,
    total_field: ArrayLike = 1.0,
) -> NDArray[np.float64]:
    """Ideal magnetometer output in the probe frame, ``B = Rᵀ·(cos D, 0, sin D)·F``."""
    r = rotation_matrix(azimuth_deg, inclination_deg, toolface_deg)
    return np.einsum("...ji,...j->...i", r, reference_field(dip_deg, total_field))


def inclination_deg(g: ArrayLike) -> NDArray[np.float64]:
    """``I = atan2(−Gx, √(Gy²+Gz²))``; defined for every non-zero G."""
    g = np.asarray(g, dtype=float)
    return np.degrees(np.arctan2(-g[..., 0], np.hypot(g[..., 1], g[..., 2])))


def _vertical(g: NDArray[np.float64]) -> NDArray[np.bool_]:
    return np.hypot(g[..., 1], g[..., 2]) <= VERTICAL_TOLERANCE * np.linalg.norm(g, axis=-1)


def toolface_deg(g: ArrayLike) -> NDArray[np.float64]:
    """``T = atan2(Gy, Gz)`` in [0, 360); NaN when the probe is vertical."""
    g = np.asarray(g, dtype=float)
    t = np.mod(np.degrees(np.arctan2(g[..., 1], g[..., 2])), 360.0)
    return np.where(_vertical(g), np.nan, t)


def level_field(g: ArrayLike, b: ArrayLike) -> NDArray[np.float64]:
    """The field levelled into the horizontal frame: ``H = Ry(I)·Rx(T)·B``."""
    g = np.asarray(g, dtype=float)
    b = np.asarray(b, dtype=float)
    i = np.radians(inclination_deg(g))
    t = np.arctan2(g[..., 1], g[..., 2])
    m = rot_y(i) @ rot_x(t)
    return np.einsum("...ij,...j->...i", m, b)


def azimuth_deg(g: ArrayLike, b: ArrayLike) -> NDArray[np.float64]:
    """``A = atan2(−Hy, Hx)`` with H the levelled field, in [0, 360); NaN when vertical."""
    g = np.asarray(g, dtype=float)
    h = level_field(g, b)
    a = np.mod(np.degrees(np.arctan2(-h[..., 1], h[..., 0])), 360.0)
    return np.where(_vertical(g), np.nan, a)


def attitude(g: ArrayLike, b: ArrayLike) -> Attitude:
    """Azimuth, inclination and toolface (degrees) from gravity and field vectors."""
    return Attitude(azimuth_deg(g, b), inclination_deg(g), toolface_deg(g))


def wrap_deg(angle_deg: ArrayLike) -> NDArray[np.float64]:
    """Wrap an angle (difference) into [−180, 180)."""
    return np.mod(np.asarray(angle_deg, dtype=float) + 180.0, 360.0) - 180.0


def dip_deg(g: ArrayLike, b: ArrayLike) -> NDArray[np.float64]:
    """Dip of the field below the horizontal, from the angle between G and B."""
    g = np.asarray(g, dtype=float)
    b = np.asarray(b, dtype=float)
    cos_to_down = np.sum(g * b, axis=-1) / (np.linalg.norm(g, axis=-1) * np.linalg.norm(b, axis=-1))
    return 90.0 - np.degrees(np.arccos(np.clip(cos_to_down, -1.0, 1.0)))
