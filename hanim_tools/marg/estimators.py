"""Orientation estimators behind one function, and their streaming classes.

Every estimator takes calibrated units (gyroscope rad/s, accelerometer
m/s², magnetometer µT, sensor axes) and returns sensor-to-earth quaternions
``(w, x, y, z)`` in the ENU earth frame (x east, y north, z up), Hamilton
product: ``v_earth = rotate(q, v_sensor)``.

``quest``
    the thesis's estimator: a first-order low-pass pre-filter on the
    accelerometer and magnetometer vectors, then QUEST (Shuster & Oh 1981,
    :mod:`hanim_tools.marg.quest`). It sees only gravity and the magnetic
    field, so every acceleration of a limb tilts its estimate.
``vqf``
    gyro-aided: the Versatile Quaternion-based Filter of D. Laidig and
    T. Seel ("VQF: Highly Accurate IMU Orientation Estimation with Bias
    Estimation and Magnetic Disturbance Rejection", Information Fusion 91,
    2023), from the ``vqf`` package: it integrates the gyroscope, corrects
    inclination from the accelerometer and heading from the magnetometer,
    estimates the gyroscope bias and rejects magnetic disturbances. It is the
    default because it is by far the more accurate (docs/benchmarks.md).

Each class has ``update()`` for one sample and ``update_batch()`` for
arrays; the two agree sample for sample (a test checks it).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .quest import quest

__all__ = [
    "QuestParams",
    "QuestEstimator",
    "VQFParams",
    "VQFEstimator",
    "ESTIMATORS",
    "DEFAULT_ESTIMATOR",
    "make_estimator",
    "estimate_orientation",
]


def _alpha(tau: float, rate_hz: float) -> float:
    """Coefficient of y += alpha (x - y) for a first-order low-pass of time constant tau."""
    if tau <= 0:
        return 1.0
    return float(1.0 - np.exp(-1.0 / (tau * rate_hz)))


def _lowpass(x: np.ndarray, alpha: float, y0: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """y[n] = y[n-1] + alpha (x[n] - y[n-1]) along axis 0, started at y0 (or x[0])."""
    from scipy.signal import lfilter

    x = np.asarray(x, dtype=float)
    if alpha >= 1.0:
        return x.copy(), x[-1].copy()
    start = x[0] if y0 is None else y0
    # lfilter's initial condition zi for b=[alpha], a=[1, alpha-1] so that y[-1] = start.
    zi = (1.0 - alpha) * np.asarray(start, dtype=float)
    y, _ = lfilter([alpha], [1.0, alpha - 1.0], x, axis=0, zi=zi[None, ...] if x.ndim > 1 else zi[None])
    return y, y[-1].copy()


@dataclass
class QuestParams:
    """QUEST estimator settings.

    ``dip_deg``: magnetic inclination, or None to track it from the data
    (the angle between the filtered acceleration and field, averaged with
    time constant ``dip_tau`` seconds). ``weights``: Shuster's (a_acc, a_mag).
    ``prefilter_tau``: the pre-filter's time constant in seconds (0: none).
    """

    dip_deg: float | None = None
    weights: tuple[float, float] = (0.5, 0.5)
    prefilter_tau: float = 0.04
    dip_tau: float = 5.0


class QuestEstimator:
    """The thesis's estimator: pre-filter, then QUEST, for one sensor."""

    def __init__(self, rate_hz: float, params: QuestParams | None = None) -> None:
        self.rate_hz = float(rate_hz)
        self.params = params or QuestParams()
        self._a = _alpha(self.params.prefilter_tau, self.rate_hz)
        self._ad = _alpha(self.params.dip_tau, self.rate_hz)
        self._acc: np.ndarray | None = None
        self._mag: np.ndarray | None = None
        self._dip: float | None = None

    def _measured_dip(self, acc: np.ndarray, mag: np.ndarray) -> np.ndarray:
        a = acc / np.linalg.norm(acc, axis=-1, keepdims=True)
        m = mag / np.linalg.norm(mag, axis=-1, keepdims=True)
        return np.arccos(np.clip(np.sum(a * m, axis=-1), -1.0, 1.0)) - np.pi / 2

    def update_batch(self, acc: np.ndarray, mag: np.ndarray, gyr: np.ndarray | None = None) -> np.ndarray:
        """(N, 4) orientations for (N, 3) accelerometer and magnetometer samples."""
        acc = np.asarray(acc, dtype=float).reshape(-1, 3)
        mag = np.asarray(mag, dtype=float).reshape(-1, 3)
        fa, self._acc = _lowpass(acc, self._a, self._acc)
        fm, self._mag = _lowpass(mag, self._a, self._mag)
        if self.params.dip_deg is not None:
            dips = np.deg2rad(self.params.dip_deg)
            return quest(fa, fm, dip_rad=dips, weights=self.params.weights)
        measured = self._measured_dip(fa, fm)
        dip, last = _lowpass(measured, self._ad, None if self._dip is None else np.asarray(self._dip))
        self._dip = float(last)
        # The reference field depends on the sample's dip estimate: QUEST with per-sample references.
        ref_mag = np.stack([np.zeros_like(dip), np.cos(dip), -np.sin(dip)], axis=1)
        return quest(fa, fm, ref_mag=ref_mag, weights=self.params.weights)

    def update(self, acc: np.ndarray, mag: np.ndarray, gyr: np.ndarray | None = None) -> np.ndarray:
        """(4,) orientation after one sample (the same recursion as :meth:`update_batch`)."""
        acc = np.asarray(acc, dtype=float)
        mag = np.asarray(mag, dtype=float)
        if self._acc is None:
            self._acc, self._mag = acc.copy(), mag.copy()
        else:
            self._acc = self._acc + self._a * (acc - self._acc)
            self._mag = self._mag + self._a * (mag - self._mag)
        if self.params.dip_deg is not None:
            return quest(self._acc, self._mag, dip_rad=np.deg2rad(self.params.dip_deg), weights=self.params.weights)
        measured = float(self._measured_dip(self._acc, self._mag))
        self._dip = measured if self._dip is None else self._dip + self._ad * (measured - self._dip)
        ref = np.array([0.0, np.cos(self._dip), -np.sin(self._dip)])
        return quest(self._acc, self._mag, ref_mag=ref, weights=self.params.weights)


@dataclass
class VQFParams:
    """Settings passed to ``vqf.VQF`` (its own defaults where None).

    ``tau_acc``/``tau_mag``: time constants (s) of the inclination and
    heading corrections; the rest are VQF's switches of the same names.
    """

    tau_acc: float | None = None
    tau_mag: float | None = None
    mag_dist_rejection: bool | None = None
    rest_bias_est: bool | None = None
    motion_bias_est: bool | None = None
    extra: dict = field(default_factory=dict)


class VQFEstimator:
    """Gyro-aided estimation with VQF for one sensor."""

    def __init__(self, rate_hz: float, params: VQFParams | None = None) -> None:
        from vqf import VQF

        self.rate_hz = float(rate_hz)
        self.params = params or VQFParams()
        p = self.params
        kw = dict(p.extra)
        for key, value in (("tauAcc", p.tau_acc), ("tauMag", p.tau_mag),
                           ("magDistRejectionEnabled", p.mag_dist_rejection),
                           ("restBiasEstEnabled", p.rest_bias_est), ("motionBiasEstEnabled", p.motion_bias_est)):
            if value is not None:
                kw[key] = value
        self._vqf = VQF(1.0 / self.rate_hz, **kw)
        self._buf = np.zeros((3, 3))

    def update(self, acc: np.ndarray, mag: np.ndarray, gyr: np.ndarray | None = None) -> np.ndarray:
        if gyr is None:
            raise ValueError("the vqf estimator needs gyroscope samples")
        b = self._buf
        b[0] = gyr
        b[1] = acc
        b[2] = mag
        self._vqf.update(b[0], b[1], b[2])
        return self._vqf.getQuat9D()

    def update_units(self, u: np.ndarray) -> np.ndarray:
        """One sample given as one row (9,) of gyr, acc, mag: the server's fast path."""
        self._vqf.update(u[0:3], u[3:6], u[6:9])
        return self._vqf.getQuat9D()

    def update_batch(self, acc: np.ndarray, mag: np.ndarray, gyr: np.ndarray | None = None) -> np.ndarray:
        if gyr is None:
            raise ValueError("the vqf estimator needs gyroscope samples")
        out = self._vqf.updateBatch(
            np.ascontiguousarray(gyr, dtype=float).reshape(-1, 3),
            np.ascontiguousarray(acc, dtype=float).reshape(-1, 3),
            np.ascontiguousarray(mag, dtype=float).reshape(-1, 3),
        )
        return out["quat9D"]


ESTIMATORS = {"quest": (QuestEstimator, QuestParams), "vqf": (VQFEstimator, VQFParams)}
DEFAULT_ESTIMATOR = "vqf"


def make_estimator(name: str, rate_hz: float, params=None):
    """A streaming estimator by name ('quest' or 'vqf')."""
    try:
        cls, _ = ESTIMATORS[name]
    except KeyError:
        raise ValueError(f"unknown estimator {name!r}; expected one of {', '.join(ESTIMATORS)}") from None
    return cls(rate_hz, params)


def estimate_orientation(acc, mag, gyr=None, *, rate_hz: float, estimator: str = DEFAULT_ESTIMATOR,
                         params=None) -> np.ndarray:
    """Sensor-to-earth (ENU) quaternions (N, 4), (w, x, y, z), for one sensor's samples.

    ``acc`` (N, 3) m/s², ``mag`` (N, 3) µT, ``gyr`` (N, 3) rad/s (needed by
    the gyro-aided estimators), sampled at ``rate_hz``. ``estimator`` is
    'vqf' (default, gyro-aided) or 'quest' (the thesis's); ``params`` its
    :class:`VQFParams` or :class:`QuestParams`.
    """
    acc = np.asarray(acc, dtype=float)
    mag = np.asarray(mag, dtype=float)
    if acc.ndim != 2 or acc.shape[1] != 3 or mag.shape != acc.shape:
        raise ValueError(f"acc and mag must be (N, 3) arrays of one shape; got {acc.shape}, {mag.shape}")
    if gyr is not None:
        gyr = np.asarray(gyr, dtype=float)
        if gyr.shape != acc.shape:
            raise ValueError(f"gyr must be {acc.shape}, got {gyr.shape}")
    return make_estimator(estimator, rate_hz, params).update_batch(acc, mag, gyr)
