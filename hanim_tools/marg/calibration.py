"""Sensor calibration: raw counts to rad/s, m/s² and µT, fitted and saved per sensor.

Model, per sensor and per triad (gyroscope, accelerometer, magnetometer)::

    value = M @ (counts - bias)

``bias`` (3,) is in counts, ``M`` (3, 3) maps counts to units and holds the
scale factors and the misalignment (non-orthogonality) of the three axes.

* The gyroscope bias comes from a still period (the mean there); its
  matrix is the nominal scale unless the file gives another.
* The accelerometer and magnetometer are fitted from a recording in which
  the sensor is turned through many orientations: the raw vectors lie on an
  ellipsoid ``(c - b)^T A (c - b) = 1``, found by linear least squares on
  the nine coefficients of a general quadric; ``b`` is its centre and
  ``M = r * sqrtm(A)`` (symmetric), with ``r`` the known magnitude (local
  gravity, local field strength). An ellipsoid fixes ``M`` only up to a
  rotation; the symmetric choice is the standard one, and the pose
  calibration of the streaming client absorbs the remaining mounting rotation.

All sensors' parameters live in one JSON calibration file keyed by sensor
id, with units and the date (:func:`dumps`, :func:`loads`).
"""

from __future__ import annotations

import datetime as _dt
import json
from dataclasses import dataclass, field

import numpy as np

from hanim_tools import jsonin
from hanim_tools.errors import CalibrationError
from hanim_tools.marg.frames import Decoder

__all__ = [
    "Triad",
    "SensorCalibration",
    "Calibration",
    "NOMINAL",
    "fit_ellipsoid",
    "fit_gyro_bias",
    "fit_sensor",
    "fit_recording",
    "SensorFit",
    "find_still",
    "dumps",
    "loads",
    "GRAVITY",
]

GRAVITY = 9.80665  # m/s², standard gravity
MAX_MISFIT = 0.05  # RMS relative distance of the vectors from the fitted ellipsoid
MIN_SPREAD = 0.05  # of the directions' second moment; 1/3 for an even spread
STILL_RATE = 0.05  # rad/s: below this a sample counts as still for the accelerometer fit
FORMAT = "hanim-tools calibration"
UNITS = {"gyr": "rad/s", "acc": "m/s^2", "mag": "uT"}

# Full scale of the 12-bit converters of the simulated and default sensors:
# +-2000 deg/s, +-8 g, +-100 uT over 4096 counts, centred at 2048.
MIDSCALE = 2048.0
FULL_SCALE = {"gyr": float(np.deg2rad(2000.0)), "acc": 8 * GRAVITY, "mag": 100.0}


@dataclass
class Triad:
    """Calibration of one three-axis sensor: ``value = matrix @ (counts - bias)``."""

    bias: np.ndarray
    matrix: np.ndarray

    def apply(self, counts: np.ndarray) -> np.ndarray:
        """Counts (..., 3) to units (..., 3)."""
        return (np.asarray(counts, dtype=float) - self.bias) @ self.matrix.T

    def to_json(self) -> dict:
        return {"bias": [float(v) for v in self.bias], "matrix": [[float(v) for v in row] for row in self.matrix]}

    @classmethod
    def from_json(cls, data, where: str) -> Triad:
        try:
            bias = np.asarray(data["bias"], dtype=float)
            matrix = np.asarray(data["matrix"], dtype=float)
        except (KeyError, TypeError, ValueError) as exc:
            raise CalibrationError(f"{where}: needs 'bias' (3 numbers) and 'matrix' (3x3)") from exc
        if bias.shape != (3,) or matrix.shape != (3, 3) or not (np.isfinite(bias).all() and np.isfinite(matrix).all()):
            raise CalibrationError(f"{where}: 'bias' must be 3 numbers and 'matrix' 3x3, all finite")
        if abs(np.linalg.det(matrix)) < 1e-12:
            raise CalibrationError(f"{where}: 'matrix' is singular")
        return cls(bias, matrix)


def nominal_triad(kind: str) -> Triad:
    return Triad(np.full(3, MIDSCALE), np.eye(3) * (FULL_SCALE[kind] / MIDSCALE))


@dataclass
class SensorCalibration:
    """The three triads of one MARG sensor."""

    gyr: Triad = field(default_factory=lambda: nominal_triad("gyr"))
    acc: Triad = field(default_factory=lambda: nominal_triad("acc"))
    mag: Triad = field(default_factory=lambda: nominal_triad("mag"))

    def apply(self, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Raw counts (..., 9) to (gyr rad/s, acc m/s², mag µT), each (..., 3)."""
        c = np.asarray(counts, dtype=float)
        return self.gyr.apply(c[..., 0:3]), self.acc.apply(c[..., 3:6]), self.mag.apply(c[..., 6:9])


NOMINAL = SensorCalibration()


@dataclass
class Calibration:
    """All sensors' calibrations; sensors missing from the file get the nominal one."""

    sensors: dict[int, SensorCalibration] = field(default_factory=dict)
    created: str = ""
    source: str = ""

    def __getitem__(self, sensor: int) -> SensorCalibration:
        return self.sensors.get(sensor, NOMINAL)


def fit_ellipsoid(points: np.ndarray, radius: float) -> Triad:
    """Fit ``radius = |M (c - b)|`` to raw vectors ``points`` (N, 3) in counts.

    Linear least squares for the quadric ``x^T Q x + p^T x = 1``, then
    ``b = -Q^{-1} p / 2``, ``A = Q / (1 + b^T Q b)`` and ``M = radius * sqrtm(A)``.
    Needs orientations spread over the sphere (at least nine, well spread).
    """
    x = np.asarray(points, dtype=float)
    if x.ndim != 2 or x.shape[1] != 3 or len(x) < 9:
        raise CalibrationError(f"an ellipsoid fit needs at least 9 vectors (N, 3); got {x.shape}")
    centre0 = x.mean(axis=0)
    scale0 = np.abs(x - centre0).max() or 1.0
    y = (x - centre0) / scale0  # conditioning
    X, Y, Z = y.T
    D = np.stack([X * X, Y * Y, Z * Z, 2 * X * Y, 2 * X * Z, 2 * Y * Z, X, Y, Z], axis=1)
    coef, *_ = np.linalg.lstsq(D, np.ones(len(y)), rcond=None)
    a, b, c, d, e, f, g, h, i = coef
    Q = np.array([[a, d, e], [d, b, f], [e, f, c]])
    p = np.array([g, h, i])
    try:
        centre = -0.5 * np.linalg.solve(Q, p)
    except np.linalg.LinAlgError as exc:
        raise CalibrationError("ellipsoid fit failed: the orientations do not span the sphere") from exc
    k = 1.0 + centre @ Q @ centre
    A = Q / k
    w, V = np.linalg.eigh(A)
    if np.any(w <= 0):
        raise CalibrationError("ellipsoid fit failed: the vectors do not lie on an ellipsoid "
                               "(turn the sensor through more orientations)")
    sqrtA = (V * np.sqrt(w)) @ V.T
    M = radius * sqrtA / scale0
    bias = centre0 + centre * scale0
    # A cluster of vectors also fits some ellipsoid; demand that the directions
    # seen from the fitted centre spread over the sphere (for a uniform spread
    # each eigenvalue of their second moment is 1/3).
    u = (x - bias) @ M.T
    norms = np.linalg.norm(u, axis=1)
    misfit = float(np.sqrt(np.mean((norms / radius - 1.0) ** 2)))
    if misfit > MAX_MISFIT:
        raise CalibrationError(
            f"ellipsoid fit failed: the vectors lie {100 * misfit:.0f}% off the fitted ellipsoid "
            "(is the sensor moving, or turned too little?)")
    u /= norms[:, None]
    spread = np.linalg.eigvalsh(u.T @ u / len(u))
    if spread[0] < MIN_SPREAD:
        raise CalibrationError(
            f"ellipsoid fit failed: the orientations cover too little of the sphere "
            f"(smallest spread {spread[0]:.3f}, need {MIN_SPREAD}); turn the sensor through more orientations")
    return Triad(bias, M)


def find_still(gyr_counts: np.ndarray, rate_hz: float, seconds: float = 1.0) -> slice:
    """The window of ``seconds`` with the least gyroscope variance (a still period)."""
    g = np.asarray(gyr_counts, dtype=float)
    n = max(2, int(round(seconds * rate_hz)))
    if len(g) < n:
        raise CalibrationError(f"need at least {seconds} s of data ({n} samples) to find a still period")
    c1 = np.cumsum(np.vstack([np.zeros(3), g]), axis=0)
    c2 = np.cumsum(np.vstack([np.zeros(3), g * g]), axis=0)
    s1 = c1[n:] - c1[:-n]
    s2 = c2[n:] - c2[:-n]
    var = (s2 - s1 * s1 / n).sum(axis=1) / n
    start = int(np.argmin(var))
    return slice(start, start + n)


def fit_gyro_bias(gyr_counts: np.ndarray, rate_hz: float, seconds: float = 1.0) -> np.ndarray:
    """Gyroscope bias (counts) as the mean over the stillest window."""
    g = np.asarray(gyr_counts, dtype=float)
    return g[find_still(g, rate_hz, seconds)].mean(axis=0)


def fit_sensor(counts: np.ndarray, rate_hz: float, *, field_ut: float = 50.0,
               gravity: float = GRAVITY, still_seconds: float = 1.0) -> SensorCalibration:
    """Fit one sensor from a recording (N, 9) of raw counts turned through many orientations."""
    c = np.asarray(counts, dtype=float)
    if c.ndim != 2 or c.shape[1] != 9:
        raise CalibrationError(f"a recording must be (N, 9) counts; got {c.shape}")
    gyr = Triad(fit_gyro_bias(c[:, 0:3], rate_hz, still_seconds), nominal_triad("gyr").matrix)
    # The accelerometer measures gravity alone only while the sensor is still, so its
    # ellipsoid is fitted to the (nearly) still samples; the magnetometer to all of them.
    rate = np.linalg.norm(gyr.apply(c[:, 0:3]), axis=1)
    still = rate < STILL_RATE
    acc_points = c[still, 3:6] if still.sum() >= 50 else c[:, 3:6]
    return SensorCalibration(gyr, fit_ellipsoid(acc_points, gravity), fit_ellipsoid(c[:, 6:9], field_ut))


@dataclass
class SensorFit:
    """What :func:`fit_recording` found for one sensor, for a summary line."""

    sensor: int
    samples: int
    still: int
    acc_spread: float  # relative spread of |acc| over the still samples
    mag_spread: float  # relative spread of |mag|


def fit_recording(data: bytes, rate_hz: float, *, field_ut: float = 50.0, gravity: float = GRAVITY,
                  still_seconds: float = 1.0, where: str = "<recording>") -> tuple[Calibration, list[SensorFit]]:
    """Fit every sensor of a raw MARG byte stream (either layout): the calibration and a summary per sensor."""

    dec = Decoder()
    by_sensor: dict[int, list] = {}
    for smp in dec.feed(data):
        by_sensor.setdefault(smp.sensor, []).append(smp.counts)
    if not by_sensor:
        raise CalibrationError(f"{where}: no MARG samples found "
                               f"({dec.stats.bytes_in} bytes, {dec.stats.crc_errors} CRC errors)")
    sensors, fits = {}, []
    for sid, rows in sorted(by_sensor.items()):
        counts = np.array(rows)
        try:
            cal = fit_sensor(counts, rate_hz, field_ut=field_ut, gravity=gravity, still_seconds=still_seconds)
        except CalibrationError as exc:
            raise CalibrationError(f"{where}: sensor {sid}: {exc}") from exc
        sensors[sid] = cal
        gyr, acc, mag = cal.apply(counts)
        still = np.linalg.norm(gyr, axis=1) < STILL_RATE
        ea = np.std(np.linalg.norm(acc[still] if still.sum() >= 50 else acc, axis=1)) / gravity
        em = np.std(np.linalg.norm(mag, axis=1)) / field_ut
        fits.append(SensorFit(sid, len(counts), int(still.sum()), float(ea), float(em)))
    return Calibration(sensors), fits


def dumps(cal: Calibration) -> str:
    """The calibration file text (JSON)."""
    created = cal.created or _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat()
    data = {
        "format": FORMAT,
        "version": 1,
        "created": created,
        "source": cal.source,
        "units": {**UNITS, "bias": "counts", "model": "value = matrix @ (counts - bias)"},
        "sensors": {
            str(k): {kind: getattr(s, kind).to_json() for kind in ("gyr", "acc", "mag")}
            for k, s in sorted(cal.sensors.items())
        },
    }
    return json.dumps(data, indent=2) + "\n"


def loads(text: str, where: str = "<calibration>") -> Calibration:
    """Parse a calibration file; raises :class:`CalibrationError` with what is wrong."""
    try:
        data = jsonin.loads(text)
    except ValueError as exc:
        raise CalibrationError(f"{where}: not JSON: {exc}") from exc
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise CalibrationError(f"{where}: not a {FORMAT} file (its 'format' field)")
    if data.get("version") != 1:
        raise CalibrationError(f"{where}: unsupported version {data.get('version')!r} (expected 1)")
    units = data.get("units", {})
    for kind, unit in UNITS.items():
        if units.get(kind) != unit:
            raise CalibrationError(f"{where}: {kind} must be in {unit}, the file says {units.get(kind)!r}")
    sensors = data.get("sensors")
    if not isinstance(sensors, dict):
        raise CalibrationError(f"{where}: needs a 'sensors' object keyed by sensor id")
    out: dict[int, SensorCalibration] = {}
    for key, value in sensors.items():
        try:
            sid = int(key)
        except ValueError:
            raise CalibrationError(f"{where}: sensor id {key!r} is not a number") from None
        if not isinstance(value, dict):
            raise CalibrationError(f"{where}: sensor {key} must be an object")
        triads = {}
        for kind in ("gyr", "acc", "mag"):
            if kind in value:
                triads[kind] = Triad.from_json(value[kind], f"{where}: sensor {key} {kind}")
            else:
                triads[kind] = nominal_triad(kind)
        out[sid] = SensorCalibration(**triads)
    return Calibration(out, created=str(data.get("created", "")), source=str(data.get("source", "")))
