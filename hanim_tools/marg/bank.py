"""One object serving all sensors: calibration, then orientation, per sensor.

The thesis's server made one QUEST object per sensor and typed each
sensor's calibration in by hand; its future work asked for one estimator
serving all sensors with the calibration from a file. :class:`SensorBank`
is that: raw counts of any sensor in, its sensor-to-earth (ENU) quaternion
(w, x, y, z) out. It is calibration plus dispatch: the estimator is one
filter over all sensors (:mod:`.estimators`), called through its public
``step``.

A sample whose units are degenerate (:func:`~.estimators.valid_samples`)
never reaches the filter; a sensor whose estimate comes out non-finite is
reset. Both are reported in :attr:`SensorBank.invalid` for the frame's status
bits.
"""

from __future__ import annotations

import numpy as np

from hanim_tools import quat

from hanim_tools.marg.calibration import Calibration
from hanim_tools.marg.estimators import DEFAULT_ESTIMATOR, make_estimator

__all__ = ["SensorBank"]


class SensorBank:
    """Calibrate and estimate the orientation of each of ``n_sensors`` sensors."""

    def __init__(self, calibration: Calibration | None, rate_hz: float, *, estimator: str = DEFAULT_ESTIMATOR,
                 params=None, n_sensors: int = 15) -> None:
        self.calibration = calibration or Calibration()
        self.rate_hz = float(rate_hz)
        self.estimator = estimator
        self.n = n_sensors
        self.filter = make_estimator(estimator, rate_hz, params, n=n_sensors)
        self.updates = np.zeros(n_sensors, dtype=np.int64)
        self.rejected = np.zeros(n_sensors, dtype=np.int64)  # degenerate samples kept out of the filter
        self.resets = np.zeros(n_sensors, dtype=np.int64)  # estimates gone bad and reset
        self.invalid = np.zeros(n_sensors, dtype=bool)  # the sensor's last sample was not taken
        self.angular_speed = np.full(n_sensors, np.nan)  # each sensor's last angular speed (rad/s), for the body's stance
        self.acc = np.full((n_sensors, 3), np.nan)  # ... and its last specific force (m/s², sensor frame)
        cal = [self.calibration[j] for j in range(n_sensors)]
        # Stacked calibration for vectorized unit conversion: value = (c - bias) @ M^T.
        self._bias = np.array([[*c.gyr.bias, *c.acc.bias, *c.mag.bias] for c in cal])
        self._mat = np.zeros((n_sensors, 9, 9))
        for j, c in enumerate(cal):
            self._mat[j, 0:3, 0:3] = c.gyr.matrix.T
            self._mat[j, 3:6, 3:6] = c.acc.matrix.T
            self._mat[j, 6:9, 6:9] = c.mag.matrix.T

    @property
    def nominal(self) -> bool:
        """True when no sensor has a calibration of its own (the converters' nominal scale)."""
        return not self.calibration.sensors

    def units(self, sensors: np.ndarray, counts: np.ndarray) -> np.ndarray:
        """Raw counts (k, 9) of the given sensors to units (k, 9): gyr rad/s, acc m/s², mag µT."""
        c = np.asarray(counts, dtype=float) - self._bias[sensors]
        return np.matmul(c[:, None, :], self._mat[sensors])[:, 0, :]

    def update(self, sensors, counts) -> np.ndarray:
        """Orientations (k, 4) after one new sample of each listed sensor; ``counts`` (k, 9).

        Each sensor may be listed once. A rejected sample leaves its sensor's
        orientation where it was and sets ``invalid`` for it.
        """
        sensors = np.asarray(sensors, dtype=np.intp).reshape(-1)
        if sensors.size and (sensors.min() < 0 or sensors.max() >= self.n):
            raise ValueError(f"sensor numbers must be 0..{self.n - 1}")
        u = self.units(sensors, np.asarray(counts, dtype=float).reshape(-1, 9))
        self.angular_speed[sensors] = quat.norm(u[:, 0:3])
        self.acc[sensors] = u[:, 3:6]
        q = self.filter.step(u[:, 0:3], u[:, 3:6], u[:, 6:9], sensors)
        ok = self.filter.last_valid
        bad = ~(np.abs((q * q).sum(axis=1) - 1.0) <= 2e-6)  # not finite (NaN fails), or off the unit sphere
        if bad.any():
            gone = sensors[bad]
            self.filter.reset(gone)
            self.resets[gone] += 1
            q[bad] = (1.0, 0.0, 0.0, 0.0)
            ok = ok & ~bad
        self.updates[sensors[ok]] += 1
        self.rejected[sensors[~ok]] += 1
        self.invalid[sensors] = ~ok
        return q
