"""Orientation estimators behind one function, and their streaming classes.

Every estimator takes calibrated units (gyroscope rad/s, accelerometer
m/s², magnetometer µT, sensor axes), in the argument order of the ``vqf``
package it sits beside (``gyr, acc, mag``), and returns sensor-to-earth
quaternions ``(w, x, y, z)`` in the ENU earth frame (x east, y north, z up),
Hamilton product: ``v_earth = rotate(q, v_sensor)``.

``quest``
    the thesis's estimator: a first-order low-pass pre-filter on the
    accelerometer and magnetometer vectors, then QUEST (Shuster & Oh 1981,
    :mod:`hanim_tools.marg.quest`). It sees only gravity and the magnetic
    field, so every acceleration of a limb tilts its estimate. It ignores
    ``gyr``.
``vqf``
    gyro-aided: the Versatile Quaternion-based Filter of D. Laidig and
    T. Seel ("VQF: Highly Accurate IMU Orientation Estimation with Bias
    Estimation and Magnetic Disturbance Rejection", Information Fusion 91,
    2023), from the ``vqf`` package: it integrates the gyroscope, corrects
    inclination from the accelerometer and heading from the magnetometer,
    estimates the gyroscope bias and rejects magnetic disturbances. It is the
    default because it is by far the more accurate (docs/benchmarks.md).
``vqf-offline``
    VQF's offline variant (``vqf.offlineVQF``) for recordings: it sees the whole recording, so it
    filters forwards and backwards and estimates the gyroscope bias from the future too. Batch
    only (:func:`estimate_orientation`); a live server cannot look ahead.

Each class is one filter over ``n`` sensors (a leading sensor axis; ``n``
None for a single sensor): ``step()`` takes one sample of some of the
sensors, ``update()`` one sample of each, ``update_batch()`` arrays of
samples; all share the same state and agree sample for sample (a test checks
it). ``get_state()``/``set_state()``/``reset()`` save, restore and clear it.

A sample that is not finite, or whose accelerometer or magnetometer vector is
(nearly) zero or the two parallel, never enters a filter's state
(:func:`valid_samples`): the estimate of that sensor stays where it was.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field

import numpy as np
from vqf import VQF

from hanim_tools.marg.quest import quest

__all__ = [
    "QuestParams",
    "QuestEstimator",
    "VQFParams",
    "VQFEstimator",
    "ESTIMATORS",
    "OFFLINE_ESTIMATORS",
    "DEFAULT_ESTIMATOR",
    "make_estimator",
    "estimate_orientation",
    "valid_samples",
]

_MIN_NORM = 1e-3  # m/s² or µT: below this a vector has no direction worth trusting
_MIN_SINE = 1e-4  # sine of the angle between gravity and the field below which they are parallel
# Lengths far beyond any body-worn sensor (12-bit converters: 35 rad/s, 78 m/s², 100 µT), short of overflow.
_MAX_GYR, _MAX_ACC, _MAX_MAG = 1e3, 1e5, 1e7


def valid_samples(gyr: np.ndarray | None, acc: np.ndarray, mag: np.ndarray) -> np.ndarray:
    """(…,) bool: the samples an estimator may take: finite, each vector's length within physical
    bounds, acc and mag non-zero and not parallel.

    On the server's path for every sample instant, so written with squared lengths and an
    explicit cross product (numpy's norm and cross cost four times as much on 15 rows).
    """
    acc = np.asarray(acc, dtype=float)
    mag = np.asarray(mag, dtype=float)
    with np.errstate(invalid="ignore", over="ignore"):
        a2 = (acc * acc).sum(-1)
        m2 = (mag * mag).sum(-1)
        ok = (a2 > _MIN_NORM**2) & (a2 <= _MAX_ACC**2) & (m2 > _MIN_NORM**2) & (m2 <= _MAX_MAG**2)
        if gyr is not None:
            gyr = np.asarray(gyr, dtype=float)
            g2 = (gyr * gyr).sum(-1)
            ok &= g2 <= _MAX_GYR**2  # NaN compares False
        cross = acc[..., _YZX] * mag[..., _ZXY] - acc[..., _ZXY] * mag[..., _YZX]
        c2 = (cross * cross).sum(-1)
        return ok & (c2 > _MIN_SINE**2 * a2 * m2)


_YZX, _ZXY = np.array([1, 2, 0]), np.array([2, 0, 1])  # a × b = a[YZX] b[ZXY] - a[ZXY] b[YZX]


def _hold(valid: np.ndarray, solved: np.ndarray, last: np.ndarray) -> np.ndarray:
    """(N, ..., 4): ``solved`` rows where ``valid``, else the last valid row before (``last`` at first)."""
    out = np.empty((len(valid), *solved.shape[1:]))
    out[valid] = solved
    idx = np.where(valid, np.arange(len(valid)), -1)
    idx = np.maximum.accumulate(idx)
    out[idx < 0] = last
    out[idx >= 0] = out[idx[idx >= 0]]
    return out


def _alpha(tau: float, rate_hz: float) -> float:
    """Coefficient of y += alpha (x - y) for a first-order low-pass of time constant tau."""
    if tau <= 0:
        return 1.0
    return float(1.0 - np.exp(-1.0 / (tau * rate_hz)))


def _lowpass(x: np.ndarray, alpha: float, y0: np.ndarray) -> np.ndarray:
    """y[n] = y[n-1] + alpha (x[n] - y[n-1]) along axis 0, with y[-1] = y0 (shape of x[0])."""
    from scipy.signal import lfilter

    if alpha >= 1.0:
        return x.copy()
    zi = ((1.0 - alpha) * y0)[None, ...]
    y, _ = lfilter([alpha], [1.0, alpha - 1.0], x, axis=0, zi=zi)
    return y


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


class _Filter:
    """What both estimators share: the sensor axis, the last estimate, validity."""

    def __init__(self, rate_hz: float, n: int | None) -> None:
        self.rate_hz = float(rate_hz)
        self.single = n is None
        self.n = 1 if n is None else int(n)
        self.quat = np.zeros((self.n, 4))
        self.quat[:, 0] = 1.0

    def _index(self, index) -> np.ndarray:
        if index is None:
            return np.arange(self.n)
        return np.asarray(index, dtype=np.intp).reshape(-1)

    def step(self, gyr, acc, mag, index=None) -> np.ndarray:
        """(k, 4): one sample (k, 3 each) for each sensor listed in ``index`` (all when None).

        Invalid samples (:func:`valid_samples`) leave their sensor's state and
        estimate unchanged. The bank uses this; :attr:`last_valid` tells which
        rows were taken.
        """
        idx = self._index(index)
        acc = np.asarray(acc, dtype=float).reshape(-1, 3)
        mag = np.asarray(mag, dtype=float).reshape(-1, 3)
        gyr = None if gyr is None else np.asarray(gyr, dtype=float).reshape(-1, 3)
        ok = valid_samples(gyr, acc, mag)
        self.last_valid = ok
        if ok.any():
            self.quat[idx[ok]] = self._step(idx[ok], None if gyr is None else gyr[ok], acc[ok], mag[ok])
        return self.quat[idx].copy()

    def update(self, gyr, acc, mag) -> np.ndarray:
        """One sample of every sensor: (4,) for a single sensor, else (n, 4)."""
        q = self.step(gyr, acc, mag)
        return q[0] if self.single else q

    def update_batch(self, gyr, acc, mag) -> np.ndarray:
        """(N, 4) for a single sensor's (N, 3) arrays; (N, n, 4) for (N, n, 3)."""
        acc = np.asarray(acc, dtype=float)
        mag = np.asarray(mag, dtype=float)
        shape = (-1, 3) if self.single else (-1, self.n, 3)
        acc, mag = acc.reshape(shape), mag.reshape(shape)
        gyr = None if gyr is None else np.asarray(gyr, dtype=float).reshape(shape)
        if self.single:
            acc, mag = acc[:, None], mag[:, None]
            gyr = None if gyr is None else gyr[:, None]
        out = np.empty((len(acc), self.n, 4))
        for j in range(self.n):  # each sensor's samples in order; invalid ones skipped, estimate held
            ok = valid_samples(None if gyr is None else gyr[:, j], acc[:, j], mag[:, j])
            solved = self._batch(j, None if gyr is None else gyr[ok, j], acc[ok, j], mag[ok, j]) \
                if ok.any() else np.zeros((0, 4))
            out[:, j] = _hold(ok, solved, self.quat[j])
            if ok.any():
                self.quat[j] = solved[-1]
        return out[:, 0] if self.single else out

    def reset(self, index=None) -> None:
        """Forget the state of the listed sensors (all when None): they start again from their next sample."""
        idx = self._index(index)
        self.quat[idx] = (1.0, 0.0, 0.0, 0.0)
        self._reset(idx)


class QuestEstimator(_Filter):
    """The thesis's estimator: pre-filter, then QUEST, for ``n`` sensors at once (vectorized)."""

    def __init__(self, rate_hz: float, params: QuestParams | None = None, *, n: int | None = None) -> None:
        super().__init__(rate_hz, n)
        self.params = params or QuestParams()
        self._a = _alpha(self.params.prefilter_tau, self.rate_hz)
        self._ad = _alpha(self.params.dip_tau, self.rate_hz)
        self._acc = np.zeros((self.n, 3))
        self._mag = np.zeros((self.n, 3))
        self._dip = np.zeros(self.n)
        self._started = np.zeros(self.n, dtype=bool)

    def _solve(self, fa: np.ndarray, fm: np.ndarray, dip: np.ndarray | None) -> np.ndarray:
        p = self.params
        if dip is None:
            return quest(fa, fm, dip_rad=np.deg2rad(p.dip_deg), weights=p.weights)
        # The reference field depends on each sample's dip estimate: QUEST with per-sample references.
        ref = np.stack([np.zeros_like(dip), np.cos(dip), -np.sin(dip)], axis=-1)
        return quest(fa, fm, ref_mag=ref, weights=p.weights)

    @staticmethod
    def _measured_dip(fa: np.ndarray, fm: np.ndarray) -> np.ndarray:
        a = fa / np.linalg.norm(fa, axis=-1, keepdims=True)
        m = fm / np.linalg.norm(fm, axis=-1, keepdims=True)
        return np.arccos(np.clip(np.sum(a * m, axis=-1), -1.0, 1.0)) - np.pi / 2

    def _step(self, idx, gyr, acc, mag) -> np.ndarray:
        first = ~self._started[idx]
        a = np.where(first, 1.0, self._a)[:, None]
        fa = self._acc[idx] + a * (acc - self._acc[idx])
        fm = self._mag[idx] + a * (mag - self._mag[idx])
        self._acc[idx], self._mag[idx] = fa, fm
        self._started[idx] = True
        if self.params.dip_deg is not None:
            return self._solve(fa, fm, None)
        ad = np.where(first, 1.0, self._ad)
        dip = self._dip[idx] + ad * (self._measured_dip(fa, fm) - self._dip[idx])
        self._dip[idx] = dip
        return self._solve(fa, fm, dip)

    def _batch(self, j: int, gyr, acc, mag) -> np.ndarray:
        # The same recursion as _step, run by lfilter: a first sample starts the filter at itself.
        start = self._started[j]
        fa = _lowpass(acc, self._a, self._acc[j] if start else acc[0])
        fm = _lowpass(mag, self._a, self._mag[j] if start else mag[0])
        self._acc[j], self._mag[j] = fa[-1], fm[-1]
        self._started[j] = True
        if self.params.dip_deg is not None:
            return self._solve(fa, fm, None)
        measured = self._measured_dip(fa, fm)
        dip = _lowpass(measured, self._ad, np.asarray(self._dip[j] if start else measured[0]))
        self._dip[j] = dip[-1]
        return self._solve(fa, fm, dip)

    def _reset(self, idx) -> None:
        self._started[idx] = False
        self._acc[idx] = self._mag[idx] = 0.0
        self._dip[idx] = 0.0

    def get_state(self) -> dict:
        return {"acc": self._acc.copy(), "mag": self._mag.copy(), "dip": self._dip.copy(),
                "started": self._started.copy(), "quat": self.quat.copy()}

    def set_state(self, state: dict) -> None:
        self._acc, self._mag = np.array(state["acc"], float), np.array(state["mag"], float)
        self._dip, self._started = np.array(state["dip"], float), np.array(state["started"], bool)
        self.quat = np.array(state["quat"], float)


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

    def kwargs(self) -> dict:
        """The settings as VQF's keyword arguments (only those given)."""
        kw = dict(self.extra)
        for key, value in (("tauAcc", self.tau_acc), ("tauMag", self.tau_mag),
                           ("magDistRejectionEnabled", self.mag_dist_rejection),
                           ("restBiasEstEnabled", self.rest_bias_est), ("motionBiasEstEnabled", self.motion_bias_est)):
            if value is not None:
                kw[key] = value
        return kw


class VQFEstimator(_Filter):
    """Gyro-aided estimation with VQF: one compiled ``vqf.VQF`` per sensor."""

    def __init__(self, rate_hz: float, params: VQFParams | None = None, *, n: int | None = None) -> None:
        super().__init__(rate_hz, n)
        self.params = params or VQFParams()
        self._filters = [self._make() for _ in range(self.n)]

    def _make(self):
        return VQF(1.0 / self.rate_hz, **self.params.kwargs())

    def _step(self, idx, gyr, acc, mag) -> np.ndarray:
        if gyr is None:
            raise ValueError("the vqf estimator needs gyroscope samples")
        out = np.empty((len(idx), 4))
        filters = self._filters
        # The server's hot path: the compiled filters are called directly, one sample each.
        for k, j in enumerate(idx.tolist()):
            v = filters[j]
            v.update(gyr[k], acc[k], mag[k])
            out[k] = v.getQuat9D()
        return out

    def _batch(self, j: int, gyr, acc, mag) -> np.ndarray:
        if gyr is None:
            raise ValueError("the vqf estimator needs gyroscope samples")
        out = self._filters[j].updateBatch(np.ascontiguousarray(gyr), np.ascontiguousarray(acc),
                                           np.ascontiguousarray(mag))
        return out["quat9D"]

    def _reset(self, idx) -> None:
        for j in idx.tolist():
            self._filters[j].resetState()

    def get_state(self) -> dict:
        return {"filters": [copy.deepcopy(f.state) for f in self._filters], "quat": self.quat.copy()}

    def set_state(self, state: dict) -> None:
        for f, s in zip(self._filters, state["filters"], strict=True):
            f.state = copy.deepcopy(s)
        self.quat = np.array(state["quat"], float)


ESTIMATORS = {"quest": (QuestEstimator, QuestParams), "vqf": (VQFEstimator, VQFParams)}
OFFLINE_ESTIMATORS = ("vqf-offline",)  # batch only: they look ahead
DEFAULT_ESTIMATOR = "vqf"


def _offline_vqf(gyr: np.ndarray, acc: np.ndarray, mag: np.ndarray, rate_hz: float,
                 params: VQFParams | None) -> np.ndarray:
    """``vqf.offlineVQF`` over one sensor's valid samples (an invalid one holds the estimate before it)."""
    from vqf import offlineVQF

    kw = (params or VQFParams()).kwargs()
    ok = valid_samples(gyr, acc, mag)
    if not ok.any():
        return np.tile([1.0, 0.0, 0.0, 0.0], (len(acc), 1))
    out = offlineVQF(np.ascontiguousarray(gyr[ok]), np.ascontiguousarray(acc[ok]), np.ascontiguousarray(mag[ok]),
                     1.0 / rate_hz, kw or None)
    return _hold(ok, out["quat9D"], np.array([1.0, 0.0, 0.0, 0.0]))


def make_estimator(name: str, rate_hz: float, params=None, *, n: int | None = None):
    """A streaming estimator by name ('quest' or 'vqf'), for one sensor or ``n``."""
    try:
        cls, _ = ESTIMATORS[name]
    except KeyError:
        raise ValueError(f"unknown estimator {name!r}; expected one of {', '.join(ESTIMATORS)}") from None
    return cls(rate_hz, params, n=n)


def estimate_orientation(gyr, acc, mag, *, rate_hz: float, estimator: str = DEFAULT_ESTIMATOR,
                         params=None) -> np.ndarray:
    """Sensor-to-earth (ENU) quaternions (N, 4), (w, x, y, z), for one sensor's samples.

    ``gyr`` (N, 3) rad/s (None for QUEST, which does not use it), ``acc``
    (N, 3) m/s², ``mag`` (N, 3) µT, sampled at ``rate_hz``: vqf's argument
    order. ``estimator`` is 'vqf' (default, gyro-aided) or 'quest' (the
    thesis's) or 'vqf-offline' (a recording's: it looks ahead); ``params`` its :class:`VQFParams`
    or :class:`QuestParams`.
    """
    acc = np.asarray(acc, dtype=float)
    mag = np.asarray(mag, dtype=float)
    if acc.ndim != 2 or acc.shape[1] != 3 or mag.shape != acc.shape:
        raise ValueError(f"acc and mag must be (N, 3) arrays of one shape; got {acc.shape}, {mag.shape}")
    if gyr is not None:
        gyr = np.asarray(gyr, dtype=float)
        if gyr.shape != acc.shape:
            raise ValueError(f"gyr must be {acc.shape}, got {gyr.shape}")
    elif estimator != "quest":
        raise ValueError(f"the {estimator} estimator needs gyroscope samples")
    if estimator == "vqf-offline":
        return _offline_vqf(gyr, acc, mag, rate_hz, params)
    return make_estimator(estimator, rate_hz, params).update_batch(gyr, acc, mag)
