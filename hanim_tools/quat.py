"""Quaternion helpers, vectorized over leading axes.

Convention everywhere in hanim-tools: quaternions are ``(w, x, y, z)``
(scalar first), combined with the Hamilton product, and describe *active*
rotations: ``rotate(q, v)`` turns the vector ``v``. A sensor's orientation
``q`` maps sensor-frame vectors into the earth frame: ``v_earth = rotate(q, v_sensor)``.
Arrays have shape ``(..., 4)`` for quaternions and ``(..., 3)`` for vectors;
the functions broadcast over the leading axes.

Everything is numpy, with no scipy: the conversion path (``hanim-rebase``) imports this module,
and scipy's import alone cost a fifth of its start-up. The tests check every function against
scipy's ``Rotation``. The X3D SFRotation conversions live here too.

The earth frame for sensor fusion is ENU (x east, y north, z up); the X3D
world and the H-Anim default pose are Y-up with the humanoid facing +Z and
its left side +X. :data:`Q_ENU_FROM_X3D` is the one rotation between them.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "multiply",
    "continuous",
    "conjugate",
    "normalize",
    "rotate",
    "from_axis_angle",
    "to_axis_angle",
    "from_matrix",
    "to_matrix",
    "arc", "angle_between",
    "from_rotvec",
    "to_rotvec",
    "slerp",
    "identity",
    "sfrotation_matrix",
    "sfrotation_from_matrix",
    "sfrotation_canonical",
    "IDENTITY_SFROTATION",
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


def _hamilton_table() -> np.ndarray:
    """The Hamilton product as a bilinear form: ``(p ⊗ q)_i = Σ_jk p_j q_k T[4j + k, i]``, (16, 4)."""
    t = np.zeros((4, 4, 4))
    # (j, k, i, sign): e_j ⊗ e_k = sign e_i for the units 1, i, j, k
    for j, k, i, sign in ((0, 0, 0, 1), (0, 1, 1, 1), (0, 2, 2, 1), (0, 3, 3, 1), (1, 0, 1, 1), (1, 1, 0, -1),
                          (1, 2, 3, 1), (1, 3, 2, -1), (2, 0, 2, 1), (2, 1, 3, -1), (2, 2, 0, -1), (2, 3, 1, 1),
                          (3, 0, 3, 1), (3, 1, 2, 1), (3, 2, 1, -1), (3, 3, 0, -1)):
        t[j, k, i] = sign
    return t.reshape(16, 4)


def _matrix_table() -> np.ndarray:
    """A rotation matrix as a quadratic form of its quaternion: ``R = Σ_jk q_j q_k K[4j + k]`` for a unit
    ``q``, (16, 9) (so a quaternion of any length gives ``|q|² R``)."""
    k = np.zeros((4, 4, 3, 3))
    w, x, y, z = range(4)
    for (a, b), sign, r, c in (
            ((w, w), 1, 0, 0), ((x, x), 1, 0, 0), ((y, y), -1, 0, 0), ((z, z), -1, 0, 0),
            ((w, w), 1, 1, 1), ((x, x), -1, 1, 1), ((y, y), 1, 1, 1), ((z, z), -1, 1, 1),
            ((w, w), 1, 2, 2), ((x, x), -1, 2, 2), ((y, y), -1, 2, 2), ((z, z), 1, 2, 2),
            ((x, y), 2, 0, 1), ((z, w), -2, 0, 1), ((x, z), 2, 0, 2), ((y, w), 2, 0, 2),
            ((x, y), 2, 1, 0), ((z, w), 2, 1, 0), ((y, z), 2, 1, 2), ((x, w), -2, 1, 2),
            ((x, z), 2, 2, 0), ((y, w), -2, 2, 0), ((y, z), 2, 2, 1), ((x, w), 2, 2, 1)):
        k[a, b, r, c] += sign
    return k.reshape(16, 9)


_HAMILTON = _hamilton_table()
_MATRIX = _matrix_table()


def multiply(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product ``p ⊗ q`` (apply q, then p), (..., 4): one outer product and one matrix product,
    where sixteen element-wise operations cost more than the arithmetic for the body's 15 joints."""
    p = np.asarray(p, dtype=float)
    q = np.asarray(q, dtype=float)
    outer = p[..., :, None] * q[..., None, :]
    return outer.reshape(*outer.shape[:-2], 16) @ _HAMILTON


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a × b`` of (..., 3) vectors (numpy's ``cross`` costs three times as much on a handful of them)."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    out[..., 0] = a1 * b2 - a2 * b1
    out[..., 1] = a2 * b0 - a0 * b2
    out[..., 2] = a0 * b1 - a1 * b0
    return out


def conjugate(q: np.ndarray) -> np.ndarray:
    """The conjugate (the inverse, for unit quaternions), (..., 4)."""
    q = np.asarray(q, dtype=float)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def norm(v: np.ndarray) -> np.ndarray:
    """The length of each (..., n) vector, (...) (linalg.norm's checks cost more than the sum here)."""
    v = np.asarray(v, dtype=float)
    return np.sqrt(np.einsum("...i,...i->...", v, v))


def normalize(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    return q / norm(q)[..., None]


def canonical(q: np.ndarray) -> np.ndarray:
    """The same rotations with ``w >= 0`` (q and -q are one rotation)."""
    q = np.asarray(q, dtype=float)
    return np.where(q[..., :1] < 0, -q, q)


def rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors ``v`` (..., 3) by quaternions ``q`` (..., 4), normalised first:
    ``v + 2w (u × v) + 2 u × (u × v)`` with ``q = (w, u)``."""
    q = normalize(q)
    v = np.asarray(v, dtype=float)
    w = q[..., :1]
    u = q[..., 1:]
    c = cross(u, v)
    return v + 2.0 * (w * c + cross(u, c))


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
    angle = np.linalg.norm(r, axis=-1, keepdims=True)
    half = 0.5 * angle
    small = angle < 1e-6
    # sin(a/2)/a, by its series near 0 (1/2 - a²/48), so tiny vectors keep their direction
    scale = np.where(small, 0.5 - angle * angle / 48.0, np.sin(half) / np.where(small, 1.0, angle))
    return np.concatenate([np.cos(half), scale * r], axis=-1)


def to_rotvec(q: np.ndarray) -> np.ndarray:
    """Rotation vectors (axis times angle in [0, pi]) of quaternions (normalised first), (..., 3)."""
    q = canonical(normalize(q))
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., :1])
    small = s < 1e-9
    # angle/s, by its series near 0 (2/w (1 + s²/(3w²))) where s is tiny
    w = np.where(small, q[..., :1], 1.0)
    scale = np.where(small, 2.0 / w * (1.0 + s * s / (3.0 * w * w)), angle / np.where(small, 1.0, s))
    return scale * v


def to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of quaternions (..., 4), normalised first (the quadratic form over
    ``|q|²``)."""
    q = np.asarray(q, dtype=float)
    outer = q[..., :, None] * q[..., None, :]
    m = outer.reshape(*q.shape[:-1], 16) @ _MATRIX
    return (m / np.einsum("...i,...i->...", q, q)[..., None]).reshape(*q.shape[:-1], 3, 3)


def from_matrix(m: np.ndarray) -> np.ndarray:
    """Unit quaternions (w >= 0) of rotation matrices (..., 3, 3), by the largest of the four
    diagonal combinations (Shepperd 1978), which keeps the square root away from zero."""
    m = np.asarray(m, dtype=float)
    shape = m.shape[:-2]
    m = m.reshape(-1, 3, 3)
    tr = np.trace(m, axis1=1, axis2=2)
    d = np.stack([tr, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], axis=1)
    k = np.argmax(d, axis=1)
    q = np.empty((len(m), 4))
    for case in range(4):
        sel = k == case
        if not sel.any():
            continue
        a = m[sel]
        if case == 0:
            s = 2.0 * np.sqrt(1.0 + tr[sel])
            q[sel] = np.stack([0.25 * s, (a[:, 2, 1] - a[:, 1, 2]) / s, (a[:, 0, 2] - a[:, 2, 0]) / s,
                               (a[:, 1, 0] - a[:, 0, 1]) / s], axis=1)
        else:
            i = case - 1
            j, l = (i + 1) % 3, (i + 2) % 3
            s = 2.0 * np.sqrt(np.maximum(1.0 + a[:, i, i] - a[:, j, j] - a[:, l, l], 1e-300))
            out = np.empty((len(a), 4))
            out[:, 0] = (a[:, l, j] - a[:, j, l]) / s
            out[:, 1 + i] = 0.25 * s
            out[:, 1 + j] = (a[:, j, i] + a[:, i, j]) / s
            out[:, 1 + l] = (a[:, l, i] + a[:, i, l]) / s
            q[sel] = out
    return canonical(normalize(q)).reshape(*shape, 4)


def arc(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The shortest rotation (w, x, y, z) turning unit vector ``a`` into unit vector ``b``."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(np.dot(a, b))
    if s < 1e-12:
        if c > 0:
            return identity()
        perp = np.cross(a, [0.0, 0.0, 1.0]) if abs(a[2]) < 0.9 else np.cross(a, [0.0, 1.0, 0.0])
        return from_axis_angle(perp / np.linalg.norm(perp), np.pi)
    return from_axis_angle(axis / s, float(np.arctan2(s, c)))


def angle_between(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """The rotation angle (radians, [0, pi]) between quaternions (normalised first), (...): accurate
    for small angles too, as ``4 atan2(|p - q|, |p + q|)`` with q on p's side, not an arccos of the dot."""
    p = normalize(p)
    q = normalize(q)
    q = np.where(np.sum(p * q, axis=-1, keepdims=True) < 0, -q, q)
    return 4.0 * np.arctan2(norm(p - q), norm(p + q))


def continuous(q: np.ndarray) -> np.ndarray:
    """The same rotations (T, ..., 4), each one's sign chosen nearest the one before along the first axis
    (q and -q are one rotation): what linear or spline interpolation of the components needs."""
    q = np.array(q, dtype=float)
    for i in range(1, len(q)):
        flip = np.sum(q[i] * q[i - 1], axis=-1) < 0
        q[i] = np.where(flip[..., None], -q[i], q[i])
    return q


def slerp(p: np.ndarray, q: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Spherical interpolation from ``p`` (t=0) to ``q`` (t=1) along the short arc, (..., 4)."""
    p = normalize(p)
    q = normalize(q)
    t = np.asarray(t, dtype=float)
    shape = np.broadcast_shapes(p.shape[:-1], q.shape[:-1], t.shape)
    p, q = np.broadcast_to(p, (*shape, 4)), np.broadcast_to(q, (*shape, 4))
    # p ⊗ exp(t · log(p⁻¹ ⊗ q)), on the short arc: the relative rotation with w >= 0.
    rel = canonical(multiply(conjugate(p), q))
    step = from_rotvec(to_rotvec(rel) * np.broadcast_to(t, shape)[..., None])
    return normalize(multiply(p, step))


# --------------------------------------------------------------------------
# X3D SFRotation (x, y, z, angle): the one home of its conversions.


def sfrotation_matrix(rotation) -> np.ndarray:
    """3x3 matrix of an SFRotation (x, y, z, angle); a zero axis or angle is the identity."""
    x, y, z, a = (float(v) for v in rotation)
    n = np.sqrt(x * x + y * y + z * z)
    if n == 0.0 or a == 0.0:
        return np.eye(3)
    x, y, z = x / n, y / n, z / n
    c, s = np.cos(a), np.sin(a)
    C = 1.0 - c
    return np.array(
        [
            [c + x * x * C, x * y * C - z * s, x * z * C + y * s],
            [y * x * C + z * s, c + y * y * C, y * z * C - x * s],
            [z * x * C - y * s, z * y * C + x * s, c + z * z * C],
        ]
    )


def sfrotation_from_matrix(R: np.ndarray) -> tuple:
    """SFRotation (unit axis, angle in [0, pi]) of a 3x3 rotation matrix; identity ``(0, 0, 1, 0)``."""
    angle = float(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))
    if angle < 1e-12:
        return IDENTITY_SFROTATION
    axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    n = np.linalg.norm(axis)
    if n < 1e-9:  # angle near pi: axis from the symmetric part
        d = np.diag(R)
        i = int(np.argmax(d))
        axis = (R[:, i] + np.eye(3)[i]) / 2.0
        n = np.linalg.norm(axis)
    axis = axis / n
    return (float(axis[0]), float(axis[1]), float(axis[2]), float(angle))


def sfrotation_canonical(rotation) -> tuple | None:
    """The same SFRotation with a unit axis and the angle in [0, pi]; None for the identity."""
    x, y, z, a = (float(v) for v in rotation)
    n = (x * x + y * y + z * z) ** 0.5
    if a == 0.0 or n == 0.0:
        return None
    x, y, z = x / n, y / n, z / n
    # (axis, -a) == (-axis, a)
    a = a % (2 * np.pi)
    if a > np.pi:
        a = 2 * np.pi - a
        x, y, z = -x, -y, -z
    if a == 0.0:
        return None
    return (x, y, z, a)


IDENTITY_SFROTATION = (0.0, 0.0, 1.0, 0.0)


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
