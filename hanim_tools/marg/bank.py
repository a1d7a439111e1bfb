"""One object serving all sensors: calibration, then orientation, per sensor.

The thesis's server made one QUEST object per sensor and typed each
sensor's calibration in by hand; its future work asked for one estimator
serving all sensors with the calibration from a file. :class:`SensorBank`
is that: raw counts of any sensor in, its sensor-to-earth (ENU) quaternion
(w, x, y, z) out. With the ``quest`` estimator the samples of one instant are
solved in one vectorized call; ``vqf`` keeps one filter per sensor (each
call is a few microseconds of compiled code).
"""

from __future__ import annotations

import numpy as np

from .calibration import Calibration
from .estimators import DEFAULT_ESTIMATOR, QuestParams, _alpha, make_estimator
from .quest import quest

__all__ = ["SensorBank"]


class SensorBank:
    """Calibrate and estimate the orientation of each of ``n_sensors`` sensors."""

    def __init__(self, calibration: Calibration | None, rate_hz: float, *, estimator: str = DEFAULT_ESTIMATOR,
                 params=None, n_sensors: int = 15) -> None:
        self.calibration = calibration or Calibration()
        self.rate_hz = float(rate_hz)
        self.estimator = estimator
        self.n = n_sensors
        self.updates = np.zeros(n_sensors, dtype=np.int64)
        if estimator == "quest":
            self.params = params or QuestParams()
            self._a = _alpha(self.params.prefilter_tau, self.rate_hz)
            self._ad = _alpha(self.params.dip_tau, self.rate_hz)
            self._acc = np.zeros((n_sensors, 3))
            self._mag = np.zeros((n_sensors, 3))
            self._dip = np.zeros(n_sensors)
        else:
            self._filters = [make_estimator(estimator, rate_hz, params) for _ in range(n_sensors)]
            self._vqfs = [getattr(f, "_vqf", None) for f in self._filters]
        cal = [self.calibration[j] for j in range(n_sensors)]
        # Stacked calibration for vectorized unit conversion: value = (c - bias) @ M^T.
        self._bias = np.array([[*c.gyr.bias, *c.acc.bias, *c.mag.bias] for c in cal])
        self._mat = np.zeros((n_sensors, 9, 9))
        for j, c in enumerate(cal):
            self._mat[j, 0:3, 0:3] = c.gyr.matrix.T
            self._mat[j, 3:6, 3:6] = c.acc.matrix.T
            self._mat[j, 6:9, 6:9] = c.mag.matrix.T

    def units(self, sensors: np.ndarray, counts: np.ndarray) -> np.ndarray:
        """Raw counts (k, 9) of the given sensors to units (k, 9): gyr rad/s, acc m/s², mag µT."""
        c = np.asarray(counts, dtype=float) - self._bias[sensors]
        return np.matmul(c[:, None, :], self._mat[sensors])[:, 0, :]

    def update(self, sensors, counts) -> np.ndarray:
        """Orientations (k, 4) after one new sample of each listed sensor; ``counts`` (k, 9)."""
        sensors = np.asarray(sensors, dtype=np.intp).reshape(-1)
        if sensors.size and (sensors.min() < 0 or sensors.max() >= self.n):
            raise ValueError(f"sensor numbers must be 0..{self.n - 1}")
        u = self.units(sensors, np.asarray(counts, dtype=float).reshape(-1, 9))
        if self.estimator == "quest":
            return self._quest(sensors, u[:, 3:6], u[:, 6:9])
        out = np.empty((len(sensors), 4))
        if self.estimator == "vqf":
            # The hot path of the server: the VQF objects are called directly.
            g3 = u.reshape(-1, 3, 3)
            vqfs = self._vqfs
            for k, j in enumerate(sensors.tolist()):
                v = vqfs[j]
                row = g3[k]
                v.update(row[0], row[1], row[2])
                out[k] = v.getQuat9D()
        else:
            for k, j in enumerate(sensors.tolist()):
                out[k] = self._filters[j].update_units(u[k])
        self.updates[sensors] += 1
        return out

    def _quest(self, sensors: np.ndarray, acc: np.ndarray, mag: np.ndarray) -> np.ndarray:
        first = self.updates[sensors] == 0
        a = np.where(first[:, None], 1.0, self._a)
        fa = self._acc[sensors] + a * (acc - self._acc[sensors])
        fm = self._mag[sensors] + a * (mag - self._mag[sensors])
        self._acc[sensors] = fa
        self._mag[sensors] = fm
        self.updates[sensors] += 1
        p = self.params
        if p.dip_deg is not None:
            return quest(fa, fm, dip_rad=np.deg2rad(p.dip_deg), weights=p.weights)
        ua = fa / np.linalg.norm(fa, axis=1, keepdims=True)
        um = fm / np.linalg.norm(fm, axis=1, keepdims=True)
        measured = np.arccos(np.clip(np.sum(ua * um, axis=1), -1.0, 1.0)) - np.pi / 2
        ad = np.where(first, 1.0, self._ad)
        dip = self._dip[sensors] + ad * (measured - self._dip[sensors])
        self._dip[sensors] = dip
        ref = np.stack([np.zeros_like(dip), np.cos(dip), -np.sin(dip)], axis=1)
        return quest(fa, fm, ref_mag=ref, weights=p.weights)
