"""Quaternion helpers, vectorized over leading axes.

Convention everywhere in hanim-tools: quaternions are ``(w, x, y, z)``
(scalar first), combined with the Hamilton product, and describe *active*
rotations: ``rotate(q, v)`` turns the vector ``v``. A sensor's orientation
``q`` maps sensor-frame vectors into the earth frame: ``v_earth = rotate(q, v_sensor)``.
Arrays have shape ``(..., 4)`` for quaternions and ``(..., 3)`` for vectors;
the functions broadcast over the leading axes.

The earth frame for sensor fusion is ENU (x east, y north, z up); the X3D
world and the H-Anim default pose are Y-up with the humanoid facing +Z and
its left side +X. :data:`Q_ENU_FROM_X3D` is the one rotation between them.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "multiply",
    "conjugate",
    "normalize",
    "rotate",
    "from_axis_angle",
    "to_axis_angle",
    "from_matrix",
    "to_matrix",
    "angle_between",
    "from_rotvec",
    "to_rotvec",
    "slerp",
    "identity",
    "canonical",
    "Q_ENU_FROM_X3D",
    "enu_from_x3d",
    "x3d_from_enu",
]


def identity(shape: tuple[int, ...] = ()) -> np.ndarray:
    """Identity quaternions of the given leading shape, (..., 4)."""
    q = np.zeros((*shape, 4))
    q[..., 0] = 1.0
    return q


def multiply(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product ``p ⊗ q`` (apply q, then p), (..., 4)."""
    p = np.asarray(p, dtype=float)
    q = np.asarray(q, dtype=float)
    pw, px, py, pz = np.moveaxis(p, -1, 0)
    qw, qx, qy, qz = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ],
        axis=-1,
    )


def conjugate(q: np.ndarray) -> np.ndarray:
    """The conjugate (the inverse, for unit quaternions), (..., 4)."""
    q = np.asarray(q, dtype=float)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def normalize(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def canonical(q: np.ndarray) -> np.ndarray:
    """The same rotations with ``w >= 0`` (q and -q are one rotation)."""
    q = np.asarray(q, dtype=float)
    return np.where(q[..., :1] < 0, -q, q)


def rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors ``v`` (..., 3) by unit quaternions ``q`` (..., 4)."""
    q = np.asarray(q, dtype=float)
    v = np.asarray(v, dtype=float)
    w = q[..., :1]
    u = q[..., 1:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def from_axis_angle(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Quaternions of rotations by ``angle`` (radians, (...)) about ``axis`` (..., 3)."""
    axis = np.asarray(axis, dtype=float)
    angle = np.asarray(angle, dtype=float)
    n = np.linalg.norm(axis, axis=-1, keepdims=True)
    unit = np.divide(axis, n, out=np.zeros_like(axis), where=n > 0)
    half = 0.5 * angle[..., None]
    return np.concatenate([np.cos(half), np.sin(half) * unit], axis=-1)


def to_axis_angle(q: np.ndarray) -> np.ndarray:
    """X3D SFRotation values (x, y, z, angle) of unit quaternions, (..., 4).

    The axis is a unit vector and the angle in [0, pi]; the identity is
    ``0 0 1 0`` (ISO/IEC 19775-1, SFRotation).
    """
    q = canonical(normalize(q))
    w = np.clip(q[..., 0], -1.0, 1.0)
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1)
    angle = 2.0 * np.arctan2(s, w)
    tiny = s < 1e-12
    axis = np.divide(v, s[..., None], out=np.zeros_like(v), where=~tiny[..., None])
    axis[tiny] = (0.0, 0.0, 1.0)
    angle = np.where(tiny, 0.0, angle)
    return np.concatenate([axis, angle[..., None]], axis=-1)


def from_rotvec(r: np.ndarray) -> np.ndarray:
    """Quaternions of rotation vectors (axis times angle, radians), (..., 3) -> (..., 4)."""
    r = np.asarray(r, dtype=float)
    angle = np.linalg.norm(r, axis=-1)
    half = 0.5 * angle
    # sin(half)/angle, with its limit 1/2 at zero
    k = np.where(angle > 1e-12, np.sin(half) / np.where(angle > 1e-12, angle, 1.0), 0.5 - angle**2 / 48.0)
    return np.concatenate([np.cos(half)[..., None], r * k[..., None]], axis=-1)


def to_rotvec(q: np.ndarray) -> np.ndarray:
    """Rotation vectors (axis times angle in [0, pi]) of unit quaternions, (..., 3)."""
    q = canonical(normalize(q))
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1)
    angle = 2.0 * np.arctan2(s, q[..., 0])
    k = np.where(s > 1e-12, angle / np.where(s > 1e-12, s, 1.0), 2.0)
    return v * k[..., None]


def to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of unit quaternions (..., 4)."""
    q = normalize(q)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def from_matrix(m: np.ndarray) -> np.ndarray:
    """Unit quaternions (w >= 0) of rotation matrices (..., 3, 3) (Shepperd's method)."""
    m = np.asarray(m, dtype=float)
    tr = np.trace(m, axis1=-2, axis2=-1)
    cands = np.stack(
        [
            np.stack([1 + tr, m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1),
            np.stack([m[..., 2, 1] - m[..., 1, 2], 1 + 2 * m[..., 0, 0] - tr, m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0]], -1),
            np.stack([m[..., 0, 2] - m[..., 2, 0], m[..., 0, 1] + m[..., 1, 0], 1 + 2 * m[..., 1, 1] - tr, m[..., 1, 2] + m[..., 2, 1]], -1),
            np.stack([m[..., 1, 0] - m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1], 1 + 2 * m[..., 2, 2] - tr], -1),
        ],
        axis=-2,
    )
    diag = np.stack([tr, m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]], -1)
    best = np.argmax(diag, axis=-1)
    q = np.take_along_axis(cands, best[..., None, None], axis=-2)[..., 0, :]
    return canonical(normalize(q))


def angle_between(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """The rotation angle (radians, [0, pi]) taking ``q`` to ``p``, (...)."""
    d = np.abs(np.sum(normalize(p) * normalize(q), axis=-1))
    return 2.0 * np.arccos(np.clip(d, 0.0, 1.0))


def slerp(p: np.ndarray, q: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Spherical interpolation from ``p`` (t=0) to ``q`` (t=1) along the short arc."""
    p = normalize(p)
    q = normalize(q)
    t = np.asarray(t, dtype=float)[..., None]
    d = np.sum(p * q, axis=-1, keepdims=True)
    q = np.where(d < 0, -q, q)
    d = np.abs(d)
    theta = np.arccos(np.clip(d, -1.0, 1.0))
    s = np.sin(theta)
    small = s < 1e-9
    a = np.where(small, 1.0 - t, np.sin((1.0 - t) * theta) / np.where(small, 1.0, s))
    b = np.where(small, t, np.sin(t * theta) / np.where(small, 1.0, s))
    return normalize(a * p + b * q)


# X3D world (Y up, humanoid facing +Z, its left +X) -> ENU (x east, y north, z up):
# the default humanoid faces north (+Z -> +y) and stands up (+Y -> +z), so its left
# side points west (+X -> -x). Columns are the images of the X3D axes.
_M_ENU_FROM_X3D = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])
Q_ENU_FROM_X3D = from_matrix(_M_ENU_FROM_X3D)


def enu_from_x3d(q_x3d: np.ndarray) -> np.ndarray:
    """Express orientations given in the X3D world as orientations in ENU.

    For an orientation ``q`` mapping a body frame into the X3D world, the
    result maps the same body frame into ENU: ``Q_ENU_FROM_X3D ⊗ q``.
    """
    return multiply(Q_ENU_FROM_X3D, q_x3d)


def x3d_from_enu(q_enu: np.ndarray) -> np.ndarray:
    """The inverse of :func:`enu_from_x3d`."""
    return multiply(conjugate(Q_ENU_FROM_X3D), q_enu)
