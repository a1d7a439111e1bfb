"""QUEST: optimal attitude from vector observations (Shuster & Oh 1981).

M. D. Shuster and S. D. Oh, "Three-axis attitude determination from vector
observations", Journal of Guidance and Control 4(1):70-77, 1981.

Given unit observation vectors ``b_i`` in the sensor frame, the matching
reference vectors ``r_i`` in the earth frame and weights ``a_i``, QUEST
finds the rotation that minimises Wahba's loss
``L = 1/2 sum a_i |b_i - A r_i|^2``. With the attitude profile matrix
``B = sum a_i b_i r_i^T``, ``S = B + B^T``, ``z = sum a_i b_i x r_i``,
``sigma = tr B``, ``kappa = tr adj S`` and ``Delta = det S``, the largest
eigenvalue ``lambda`` of Davenport's K matrix is the root near ``sum a_i``
of ``lambda^4 - (a + b) lambda^2 - c lambda + (a b + c sigma - d) = 0``
with ``a = sigma^2 - kappa``, ``b = sigma^2 + z.z``, ``c = Delta + z.S z``,
``d = z.S^2 z`` (for two observations Shuster gives it in closed form, which
Newton-Raphson on this equation then polishes), and the optimal quaternion
is ``(gamma, X)`` normalised, ``alpha = lambda^2 - sigma^2 + kappa``,
``beta = lambda - sigma``, ``gamma = (lambda + sigma) alpha - Delta``,
``X = (alpha I + beta S + S^2) z``.

Conventions: Shuster's quaternion is vector-first and describes ``A``, the
matrix from the reference to the body frame. Since ``A(q) = R(w, v)^T`` for
the Hamilton rotation matrix ``R``, the Hamilton quaternion ``(w, x, y, z) =
(gamma, X)`` is the *sensor-to-earth* orientation, which is what this module
returns: ``v_earth = rotate(q, v_sensor)``. The earth frame is ENU (x east,
y north, z up), so an accelerometer at rest measures the reference ``(0, 0, 1)``
(it feels the support force, upward) and the magnetic reference for an
inclination (dip) ``δ`` below the horizon is ``(0, cos δ, -sin δ)``.

Rotations of (nearly) 180 degrees make ``gamma`` and the Gibbs vector
degenerate; Shuster's method of sequential rotations solves those samples
again with the reference frame turned 180 degrees about x, y or z (whichever
puts the attitude furthest from 180 degrees) and turns the answer back.
"""

from __future__ import annotations

import numpy as np

from hanim_tools.quat import conjugate, multiply

__all__ = ["quest", "reference_vectors", "GRAVITY_REF"]

GRAVITY_REF = np.array([0.0, 0.0, 1.0])


def reference_vectors(dip_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """ENU reference directions: gravity's reaction (up) and the magnetic field.

    ``dip_rad`` is the magnetic inclination, positive below the horizon (about
    60 degrees in mid northern latitudes).
    """
    return GRAVITY_REF.copy(), np.array([0.0, np.cos(dip_rad), -np.sin(dip_rad)])


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


def _solve(b1, b2, r1, r2, a1, a2, iterations: int):
    """QUEST for two observation pairs; returns (gamma, X) unnormalised.

    Written out in components over (N,) arrays: at a million samples the
    (N, 3, 3) matrix products of the textbook form cost more than the maths.
    lambda starts from Shuster's closed form for two observations,
    ``lambda^2 = a1^2 + a2^2 + 2 a1 a2 [(b1.b2)(r1.r2) + |b1 x b2||r1 x r2|]``,
    and ``iterations`` Newton-Raphson steps on the characteristic equation polish it.
    """
    bx1, by1, bz1 = b1[:, 0], b1[:, 1], b1[:, 2]
    bx2, by2, bz2 = b2[:, 0], b2[:, 1], b2[:, 2]
    rx1, ry1, rz1 = r1[:, 0], r1[:, 1], r1[:, 2]
    rx2, ry2, rz2 = r2[:, 0], r2[:, 1], r2[:, 2]
    # B = a1 b1 r1^T + a2 b2 r2^T
    B00 = a1 * bx1 * rx1 + a2 * bx2 * rx2
    B01 = a1 * bx1 * ry1 + a2 * bx2 * ry2
    B02 = a1 * bx1 * rz1 + a2 * bx2 * rz2
    B10 = a1 * by1 * rx1 + a2 * by2 * rx2
    B11 = a1 * by1 * ry1 + a2 * by2 * ry2
    B12 = a1 * by1 * rz1 + a2 * by2 * rz2
    B20 = a1 * bz1 * rx1 + a2 * bz2 * rx2
    B21 = a1 * bz1 * ry1 + a2 * bz2 * ry2
    B22 = a1 * bz1 * rz1 + a2 * bz2 * rz2
    s00, s11, s22 = 2 * B00, 2 * B11, 2 * B22
    s01, s02, s12 = B01 + B10, B02 + B20, B12 + B21
    zx, zy, zz = B12 - B21, B20 - B02, B01 - B10
    sigma = B00 + B11 + B22
    c00 = s11 * s22 - s12 * s12
    c11 = s00 * s22 - s02 * s02
    c22 = s00 * s11 - s01 * s01
    kappa = c00 + c11 + c22
    delta = s00 * c00 - s01 * (s01 * s22 - s12 * s02) + s02 * (s01 * s12 - s11 * s02)
    # S z and S^2 z
    t0 = s00 * zx + s01 * zy + s02 * zz
    t1 = s01 * zx + s11 * zy + s12 * zz
    t2 = s02 * zx + s12 * zy + s22 * zz
    u0 = s00 * t0 + s01 * t1 + s02 * t2
    u1 = s01 * t0 + s11 * t1 + s12 * t2
    u2 = s02 * t0 + s12 * t1 + s22 * t2
    # Closed-form lambda for two observations.
    bdot = bx1 * bx2 + by1 * by2 + bz1 * bz2
    rdot = rx1 * rx2 + ry1 * ry2 + rz1 * rz2
    bcross = np.sqrt(np.maximum(0.0, 1.0 - bdot * bdot))
    rcross = np.sqrt(np.maximum(0.0, 1.0 - rdot * rdot))
    lam = np.sqrt(np.maximum(0.0, a1 * a1 + a2 * a2 + 2 * a1 * a2 * (bdot * rdot + bcross * rcross)))
    if iterations:
        a = sigma * sigma - kappa
        b = sigma * sigma + zx * zx + zy * zy + zz * zz
        c = delta + zx * t0 + zy * t1 + zz * t2
        d = zx * u0 + zy * u1 + zz * u2
        k = a * b + c * sigma - d
        for _ in range(iterations):
            lam2 = lam * lam
            f = lam2 * lam2 - (a + b) * lam2 - c * lam + k
            fp = 4.0 * lam2 * lam - 2.0 * (a + b) * lam - c
            lam = lam - f / np.where(fp != 0, fp, 1.0)
    alpha = lam * lam - sigma * sigma + kappa
    beta = lam - sigma
    gamma = (lam + sigma) * alpha - delta
    X = np.stack([alpha * zx + beta * t0 + u0, alpha * zy + beta * t1 + u1, alpha * zz + beta * t2 + u2], axis=1)
    return gamma, X


def quest(
    acc: np.ndarray,
    mag: np.ndarray,
    *,
    dip_rad: float = np.deg2rad(60.0),
    weights: tuple[float, float] = (0.5, 0.5),
    ref_acc: np.ndarray | None = None,
    ref_mag: np.ndarray | None = None,
    iterations: int = 1,
) -> np.ndarray:
    """Sensor-to-earth (ENU) quaternions (w, x, y, z) from accelerometer and magnetometer vectors.

    ``acc``, ``mag``: (N, 3) or (3,), any units (they are normalised).
    ``weights``: (a_acc, a_mag), Shuster's a_i (relative inverse variances).
    The references default to :func:`reference_vectors` of ``dip_rad``; give
    ``ref_acc``/``ref_mag`` to use others. Returns (N, 4) (or (4,)) with w >= 0.
    """
    acc = np.asarray(acc, dtype=float)
    mag = np.asarray(mag, dtype=float)
    single = acc.ndim == 1
    acc = np.atleast_2d(acc)
    mag = np.atleast_2d(mag)
    if acc.shape != mag.shape or acc.shape[-1] != 3:
        raise ValueError(f"acc and mag must both be (N, 3); got {acc.shape} and {mag.shape}")
    n = len(acc)
    r_acc, r_mag = reference_vectors(dip_rad)
    if ref_acc is not None:
        r_acc = _unit(np.asarray(ref_acc, dtype=float))
    if ref_mag is not None:
        r_mag = _unit(np.asarray(ref_mag, dtype=float))
    b1, b2 = _unit(acc), _unit(mag)
    r1 = np.broadcast_to(r_acc, (n, 3))
    r2 = np.broadcast_to(r_mag, (n, 3))
    a1 = np.full(n, float(weights[0]))
    a2 = np.full(n, float(weights[1]))
    gamma, X = _solve(b1, b2, r1, r2, a1, a2, iterations)
    q = np.concatenate([gamma[:, None], X], axis=1)
    norm = np.linalg.norm(q, axis=1)
    # Near 180 degrees gamma -> 0 and loses its precision: Shuster's sequential rotations.
    bad = np.abs(gamma) < 0.1 * norm
    bad |= norm < 1e-12
    if np.any(bad):
        q[bad] = _sequential(b1[bad], b2[bad], r1[bad], r2[bad], a1[bad], a2[bad], iterations)
        norm = np.linalg.norm(q, axis=1)
    q = q / norm[:, None]
    q = np.where(q[:, :1] < 0, -q, q)
    return q[0] if single else q


# The 180-degree rotations about x, y, z as matrices (diagonal) and quaternions.
_FLIPS = (np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0]))
_FLIP_Q = (np.array([0.0, 1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0, 0.0]), np.array([0.0, 0.0, 0.0, 1.0]))


def _sequential(b1, b2, r1, r2, a1, a2, iterations):
    """Solve again in reference frames turned 180 degrees about x, y and z; keep the best.

    With references ``r' = F r`` (F a 180-degree turn), QUEST gives ``q'`` with
    ``R(q') = F R(q)``, so ``q = q_F^* ⊗ q'``. The best frame is the one where
    ``|gamma'|`` is largest relative to its norm: the attitude furthest from 180°.
    """

    cands, scores, norms = [], [], []
    for F, qF in zip(_FLIPS, _FLIP_Q):
        g, X = _solve(b1, b2, r1 @ F, r2 @ F, a1, a2, iterations)
        qp = np.concatenate([g[:, None], X], axis=1)
        norm = np.linalg.norm(qp, axis=1)
        scores.append(np.abs(g) / np.where(norm > 0, norm, 1.0))
        norms.append(norm)
        cands.append(multiply(conjugate(qF), qp / np.where(norm > 0, norm, 1.0)[:, None]))
    scores_a = np.stack(scores)
    norms_a = np.stack(norms)
    # A candidate whose (gamma, X) all but vanished is degenerate, whatever its ratio says.
    scores_a[norms_a < 1e-6 * norms_a.max(axis=0)] = -1.0
    pick = np.argmax(scores_a, axis=0)
    best = np.stack(cands)[pick, np.arange(len(pick))]
    return best
