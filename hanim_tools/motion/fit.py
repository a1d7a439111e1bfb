"""A performer's leg lengths fitted from a recording of them walking, as SlimeVR's AutoBone fits
proportions: the lengths for which the standing foot does not slide.

Orientations alone cannot tell a long leg from a short one (every place scales with the lengths, and
a planted foot stays planted at any scale), so the fit takes the pelvis's accelerometer as well: while
a foot stands, its lowest sole point ``c`` is fixed, so the root is at ``c - v(t)`` with ``v`` the chain
from the root to that point::

    v(t) = R_root · o_hip + thigh · R_thigh · u_thigh + shank · R_shank · u_shank + R_foot · s

(``o_hip`` the hip's offset from the root, ``u`` each segment's direction in the default pose, ``s`` the
sole point from the ankle). The root's acceleration is then ``-v''(t)``, and the pelvis sensor measures it
(its specific force plus gravity): for every standing sample ``f(t) + g = -v''(t)``, linear in the two
lengths. Both feet and every stance of a walk give equations; the least-squares solution is the fit.
The second derivatives are second differences of the segments' directions, set against the
accelerometer integrated under the same difference, both sides through the same Savitzky-Golay filter. The pelvis sensor is not at the root: its place on the pelvis (three more unknowns,
also linear) is fitted with the lengths, so the pelvis's turning does not bias them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hanim_tools import quat
from hanim_tools.errors import HanimError

__all__ = ["LegFit", "fit_legs"]

GRAVITY = 9.81


@dataclass
class LegFit:
    """Fitted lengths (metres), the samples used, the RMS of the residual acceleration (m/s²), and where
    the pelvis sensor was found."""

    thigh: float
    shank: float
    samples: int
    residual: float
    sensor: np.ndarray  # (3,) the pelvis sensor's place from the root, in the pelvis's frame (metres)


def _second_difference(x: np.ndarray, rate: float, window: int) -> np.ndarray:
    """The second difference (x[i+1] - 2 x[i] + x[i-1]) / dt², smoothed by :func:`_smoothed`."""
    d = np.zeros_like(x)
    d[1:-1] = (x[2:] - 2.0 * x[1:-1] + x[:-2]) * rate * rate
    d[0], d[-1] = d[1], d[-2]
    return _smoothed(d, window)


def _as_second_difference(a: np.ndarray, window: int) -> np.ndarray:
    """What the second difference of a path is in terms of its acceleration ``a`` (the integral of ``a``
    under the second difference's triangle, to fourth order: (a[i-1] + 10 a[i] + a[i+1]) / 12), smoothed
    alike: both sides of the equation go through the same filter, so the filter leaves them equal."""
    out = a.copy()
    out[1:-1] = (a[:-2] + 10.0 * a[1:-1] + a[2:]) / 12.0
    return _smoothed(out, window)


def _smoothed(x: np.ndarray, window: int) -> np.ndarray:
    from scipy.signal import savgol_filter

    return savgol_filter(x, window, 3, axis=0, mode="interp")


def _lstsq(A: np.ndarray, b: np.ndarray, sensor_cols: slice) -> np.ndarray:
    """Least squares with a weak prior on the sensor's place (0 give or take 0.15 m, against 0.1 m/s² per
    equation): the directions the pelvis hardly turns about (the vertical, in a walk) leave it unknown,
    not wild."""
    prior = np.zeros((3, A.shape[1]))
    prior[:, sensor_cols] = np.eye(3) * (0.1 / 0.15)
    x, *_ = np.linalg.lstsq(np.vstack([A, prior]), np.concatenate([b, np.zeros(3)]), rcond=None)
    return x


def fit_legs(world: np.ndarray, pelvis_force: np.ndarray, stance: np.ndarray, *, parents, offsets, legs,
             soles: np.ndarray, rate: float, window: float = 0.15, margin: int = 3) -> LegFit:
    """Thigh and shank lengths (the same on both sides) from segment world orientations (N, J, 4) (X3D
    frame), the pelvis sensor's specific force in that frame (N, 3), m/s², and each leg's stance (N, L)
    (True where the foot stands). ``legs``: per leg (hip, knee, ankle) joint indices; ``offsets`` (J, 3)
    the default pose's (only directions of the thigh and shank are used, and the hip and sole as they
    are); ``soles`` (k, 3) the sole's points in the foot's frame, from the ankle. ``window`` seconds:
    the derivative filter's length; ``margin`` samples (at least half the filter's window) left out at
    each end of a stance and around each change of pivot (heel to ball). The stance wanted is of planted
    feet (:class:`~.root.RootOptions` ``rolling=False``), whose pivot is one of the sole's points.

    Two stages. An orientation estimator's inclination correction bends the horizontal specific force:
    it tilts a little with every acceleration and so takes a share of it for gravity (VQF: a few per
    cent at walking frequencies), which shortens legs fitted on all three axes by as much; it scales the
    thigh's and the shank's alike, though. So the thigh's share of the leg comes from all three axes,
    and the leg's length from the vertical alone, which a small tilt leaves as it is."""
    world = np.asarray(world, dtype=float)
    n = len(world)
    w = max(7, int(round(window * rate)) | 1)
    if n < 2 * w:
        raise HanimError(f"a fit of the legs needs more than {2 * w} samples, got {n}")
    offsets = np.asarray(offsets, dtype=float)
    acc = _as_second_difference(np.asarray(pelvis_force, dtype=float) - np.array([0.0, GRAVITY, 0.0]), w)
    # the pelvis sensor sits off the root: its turning adds (W_root r)'', linear in its place r (3 unknowns)
    d_axes = np.stack([_second_difference(quat.rotate(world[:, 0], e), rate, w) for e in np.eye(3)], axis=-1)
    got_t, got_s, got_ax, got_b = [], [], [], []
    for k, (hip, knee, ankle) in enumerate(legs):
        u_thigh = offsets[knee] / np.linalg.norm(offsets[knee])
        u_shank = offsets[ankle] / np.linalg.norm(offsets[ankle])
        t_dir = quat.rotate(world[:, hip], u_thigh)
        s_dir = quat.rotate(world[:, knee], u_shank)
        hip_vec = quat.rotate(world[:, 0], offsets[hip])
        pts = np.stack([quat.rotate(world[:, ankle], p) for p in soles], axis=1)  # (N, k, 3) from the ankle
        # the pivot: the sole point lowest along the chain (the ankle's height alike for every point); each
        # point's own path is differentiated, so a change of pivot (heel to ball) is no jump
        pivot = np.argmin(pts[:, :, 1], axis=1)
        # samples whose whole filter window stands on the same pivot: the equation holds all through it
        use = np.asarray(stance[:, k], dtype=bool).copy()
        for p in range(len(soles)):
            keep = use & (pivot == p)
            for _ in range(max(margin, w // 2)):
                keep[1:-1] &= keep[:-2] & keep[2:]
                keep[0] = keep[-1] = False
            use = np.where(pivot == p, keep, use)
        if not use.any():
            continue
        d_pts = _second_difference(pts, rate, w)
        d_rest = _second_difference(hip_vec, rate, w) + d_pts[np.arange(n), pivot]
        # f + g = -(d_rest + thigh d_t + shank d_s) + (W_root r)''  (r: the sensor's place on the pelvis)
        #   ->  thigh (-d_t) + shank (-d_s) + r . d_axes = acc + d_rest
        got_t.append(-_second_difference(t_dir, rate, w)[use])
        got_s.append(-_second_difference(s_dir, rate, w)[use])
        got_ax.append(d_axes[use])
        got_b.append((acc + d_rest)[use])
    if not got_t:
        raise HanimError("no standing foot in the recording to fit the legs from (walk for 30 s or more)")
    dt, ds, dax, b = (np.concatenate(x) for x in (got_t, got_s, got_ax, got_b))
    # 1. The thigh's share: all three axes.
    A = np.concatenate([dt[..., None], ds[..., None], dax], axis=-1).reshape(-1, 5)
    x = _lstsq(A, b.reshape(-1), slice(2, 5))
    if not (x[0] > 0 and x[1] > 0):
        raise HanimError(f"the fitted legs are not a person's (thigh {x[0]:.3f} m, shank {x[1]:.3f} m): the "
                         "recording may hold too little walking, or the pelvis sensor's data is off")
    share = x[0] / (x[0] + x[1])
    # 2. The leg's length: the vertical.
    col = share * dt[:, 1] + (1.0 - share) * ds[:, 1]
    A2 = np.concatenate([col[:, None], dax[:, 1]], axis=1)
    y = _lstsq(A2, b[:, 1], slice(1, 4))
    thigh, shank = y[0] * share, y[0] * (1.0 - share)
    if not (0.15 < thigh < 1.0 and 0.15 < shank < 1.0):
        raise HanimError(f"the fitted legs are not a person's (thigh {thigh:.3f} m, shank {shank:.3f} m): the "
                         "recording may hold too little walking, or the pelvis sensor's data is off")
    resid = A2 @ y - b[:, 1]
    return LegFit(float(thigh), float(shank), int(len(b)), float(np.sqrt(np.mean(resid ** 2))), y[1:4].copy())
