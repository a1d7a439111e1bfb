"""Logs of commercial IMUs: their CSV text in, each device's samples in SI units out, on one clock.

Two layouts are read (text in, arrays out; the folder walk is :mod:`hanim_tools.recording.imu`'s):

* **x-io** (NGIMU and x-IMU3 software logs): one folder per device, ``<name> <serial> (<interface>)``, with
  ``Inertial.csv`` (``Timestamp (us)``, gyroscope x y z in deg/s, accelerometer x y z in g),
  ``Magnetometer.csv`` (x y z; the units the header names, normalised "a.u." in the NGIMU's) and
  ``Quaternion.csv`` (the device's own AHRS orientation, w x y z, sensor to earth in North-West-Up);
* **generic CSV**, one file for every sensor: a header naming the columns ``time``, ``sensor``,
  ``gyro_x``..``gyro_z``, ``acc_x``..``acc_z`` and ``mag_x``..``mag_z``, each with its unit in
  parentheses (``time (s)``/``(ms)``/``(us)``, ``gyro_x (rad/s)``/``(deg/s)``, ``acc_x (m/s^2)``/``(g)``,
  ``mag_x (uT)``/``(nT)``/``(G)``/``(a.u.)``), then one row per sample of one sensor (named by a joint or a
  device name), in any order.

:func:`on_one_clock` puts every device on one uniform clock: the devices' own clocks where they share
an epoch (their first samples within a second of each other: synchronised, as x-io's software sets
them), else each from its own first sample (logging started together); inertial samples interpolated
linearly onto the clock, the magnetometer's slower ones too; a gap of more than :data:`MAX_GAP` seconds
leaves the device absent there.

Units out: seconds, rad/s, m/s², the magnetometer as logged (its direction is what the estimators use);
quaternions (w, x, y, z), sensor to earth in ENU (:data:`Q_ENU_FROM_NWU` turns x-io's North-West-Up).
"""

from __future__ import annotations

import re
import warnings
from dataclasses import dataclass, field

import numpy as np

from hanim_tools import quat
from hanim_tools.errors import HanimError

__all__ = ["DeviceLog", "ImuLog", "parse_xio_csv", "parse_generic_csv", "on_one_clock", "OnClock", "MAX_GAP",
           "MAX_ROWS", "Q_ENU_FROM_NWU", "GRAVITY"]

GRAVITY = 9.80665
MAX_GAP = 0.2  # seconds without a sample that leave a device absent
MAX_ROWS = 5_000_000  # rows read from one file
# NWU (x north, y west, z up) to ENU: a turn of +90 degrees about the vertical
Q_ENU_FROM_NWU = quat.from_axis_angle(np.array([0.0, 0.0, 1.0]), np.pi / 2)

_TIME = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "µs": 1e-6}
_GYRO = {"rad/s": 1.0, "deg/s": np.pi / 180.0, "dps": np.pi / 180.0}
_ACC = {"m/s^2": 1.0, "m/s2": 1.0, "m/s²": 1.0, "g": GRAVITY}
_MAG = {"ut": 1.0, "µt": 1.0, "nt": 1e-3, "g": 100.0, "gauss": 100.0, "a.u.": 1.0, "au": 1.0}


@dataclass
class DeviceLog:
    """One device's samples: ``name`` (as logged), ``serial``; inertial times (N,) s on its own clock, ``gyr``
    (N, 3) rad/s, ``acc`` (N, 3) m/s²; magnetometer times (M,) and ``mag`` (M, 3); its own orientations
    (K, 4), ENU, with their times, where it logged them."""

    name: str
    serial: str = ""
    t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    gyr: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    acc: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    t_mag: np.ndarray = field(default_factory=lambda: np.zeros(0))
    mag: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    t_quat: np.ndarray = field(default_factory=lambda: np.zeros(0))
    quat: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))


@dataclass
class ImuLog:
    """Every device of a log, and where it came from (for messages)."""

    devices: list[DeviceLog]
    source: str = ""


def _unit(header: str) -> tuple[str, str]:
    """A column header's name (lower case, words joined by '_') and its unit (lower case, '' for none)."""
    m = re.match(r"\s*(.*?)\s*(?:\(([^)]*)\))?\s*$", header)
    name = re.sub(r"\s+", "_", (m.group(1) if m else header).strip().lower())
    return name, (m.group(2) or "").strip().lower() if m else ""


def _table(text: str, where: str, ncols: int | None = None) -> tuple[list[str], np.ndarray]:
    """A CSV of numbers under one header line: (the header's fields, the rows (N, C) as floats)."""
    text = text.lstrip("\ufeff")
    head, _, body = text.partition("\n")
    cols = [c.strip() for c in head.rstrip("\r").split(",")]
    if not cols or not cols[0]:
        raise HanimError(f"{where}: no header line naming the columns")
    if body.count("\n") > MAX_ROWS:
        raise HanimError(f"{where}: more than {MAX_ROWS} rows; refused")
    rows = [r for r in body.replace("\r", "").split("\n") if r.strip()]
    C = len(cols)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        try:
            data = np.array([[float(v) for v in r.split(",")] for r in rows], dtype=float) if rows else np.zeros((0, C))
        except ValueError:
            for n, r in enumerate(rows, 2):
                parts = r.split(",")
                if len(parts) != C:
                    raise HanimError(f"{where}:{n}: {len(parts)} values where the header names {C}") from None
                for v in parts:
                    try:
                        float(v)
                    except ValueError:
                        raise HanimError(f"{where}:{n}: {v.strip()[:30]!r} is not a number") from None
            raise HanimError(f"{where}: rows of unequal length") from None
    if data.ndim != 2 or data.shape[1] != C:
        raise HanimError(f"{where}: rows of unequal length (the header names {C} columns)")
    if not np.isfinite(data).all():
        n = int(np.flatnonzero(~np.isfinite(data).all(axis=1))[0]) + 2
        raise HanimError(f"{where}:{n}: a value that is not a finite number")
    return cols, data


def _times(t: np.ndarray, unit: str, where: str) -> np.ndarray:
    scale = _TIME.get(unit)
    if scale is None:
        raise HanimError(f"{where}: a time in {unit or 'no unit'!r}; expected s, ms or us")
    t = t * scale
    if len(t) > 1 and np.any(np.diff(t) <= 0):
        # a logger's repeated or stepped-back timestamp: keep the samples in order, drop the repeats
        keep = np.concatenate([[True], np.diff(t) > 0])
        if keep.sum() < 0.5 * len(t):
            raise HanimError(f"{where}: its timestamps do not increase")
        return t, keep
    return t, np.ones(len(t), dtype=bool)


def parse_xio_csv(text: str, kind: str, where: str) -> tuple[np.ndarray, ...]:
    """One x-io CSV file: ``kind`` "inertial" -> (t, gyr, acc); "magnetometer" -> (t, mag); "quaternion" ->
    (t, q ENU). Units from the header (deg/s, g, microseconds as the software writes them)."""
    cols, data = _table(text, where)
    names = [_unit(c) for c in cols]
    if not names[0][0].startswith("timestamp") and names[0][0] != "time":
        raise HanimError(f"{where}: its first column is not the timestamp (got {cols[0]!r})")
    t, keep = _times(data[:, 0], names[0][1], where)
    data, t = data[keep], t[keep]
    if kind == "inertial":
        if len(cols) < 7:
            raise HanimError(f"{where}: an inertial log has a timestamp, 3 gyroscope and 3 accelerometer columns")
        g_unit, a_unit = names[1][1], names[4][1]
        if g_unit not in _GYRO or a_unit not in _ACC:
            raise HanimError(f"{where}: gyroscope in {g_unit!r} or accelerometer in {a_unit!r}: expected deg/s or "
                             "rad/s, and g or m/s^2")
        return t, data[:, 1:4] * _GYRO[g_unit], data[:, 4:7] * _ACC[a_unit]
    if kind == "magnetometer":
        if len(cols) < 4:
            raise HanimError(f"{where}: a magnetometer log has a timestamp and 3 columns")
        return t, data[:, 1:4] * _MAG.get(names[1][1], 1.0)
    if kind == "quaternion":
        if len(cols) < 5:
            raise HanimError(f"{where}: a quaternion log has a timestamp and w, x, y, z")
        q = data[:, 1:5]
        norms = np.linalg.norm(q, axis=1, keepdims=True)
        if np.any(norms < 0.5):
            raise HanimError(f"{where}: a quaternion far from unit length")
        return t, quat.multiply(Q_ENU_FROM_NWU, q / norms)
    raise ValueError(kind)


_GENERIC = {"gyro": ("gyro_x", "gyro_y", "gyro_z"), "acc": ("acc_x", "acc_y", "acc_z"),
            "mag": ("mag_x", "mag_y", "mag_z")}


def parse_generic_csv(text: str, where: str) -> ImuLog:
    """The generic CSV (module docstring): one :class:`DeviceLog` per sensor named in the ``sensor`` column."""
    text = text.lstrip("\ufeff")
    head, _, body = text.partition("\n")
    cols = [_unit(c) for c in head.rstrip("\r").split(",")]
    index = {n: k for k, (n, _) in enumerate(cols)}
    missing = [c for c in ("time", "sensor", *_GENERIC["gyro"], *_GENERIC["acc"]) if c not in index]
    if missing:
        raise HanimError(f"{where}: the header must name time, sensor, gyro_x..z, acc_x..z and mag_x..z; missing "
                         f"{', '.join(missing)}")
    units = {n: u for n, u in cols}
    t_scale = _TIME.get(units["time"])
    g_scale = _GYRO.get(units["gyro_x"])
    a_scale = _ACC.get(units["acc_x"])
    if not all(c in index for c in _GENERIC["mag"]):
        raise HanimError(f"{where}: the header must name mag_x, mag_y and mag_z too (the magnetometer gives the "
                         "heading)")
    has_mag = True
    m_scale = _MAG.get(units["mag_x"], None)
    for what, got, unit, known in (("time", t_scale, units["time"], _TIME), ("gyro", g_scale, units["gyro_x"], _GYRO),
                                   ("acc", a_scale, units["acc_x"], _ACC),
                                   ("mag", m_scale, units.get("mag_x", ""), _MAG)):
        if got is None:
            raise HanimError(f"{where}: {what} in {unit or 'no unit'!r}; expected one of {', '.join(known)} in "
                             "parentheses after the column name")
    rows: dict[str, list] = {}
    lines = body.replace("\r", "").split("\n")
    if len(lines) > MAX_ROWS:
        raise HanimError(f"{where}: more than {MAX_ROWS} rows; refused")
    need = [index[c] for c in ("time", *_GENERIC["gyro"], *_GENERIC["acc"])] + (
        [index[c] for c in _GENERIC["mag"]] if has_mag else [])
    s_col = index["sensor"]
    for n, line in enumerate(lines, 2):
        if not line.strip():
            continue
        parts = line.split(",")
        if len(parts) != len(cols):
            raise HanimError(f"{where}:{n}: {len(parts)} values where the header names {len(cols)}")
        name = parts[s_col].strip()
        if not name:
            raise HanimError(f"{where}:{n}: no sensor named")
        try:
            vals = [float(parts[k]) for k in need]
        except ValueError:
            raise HanimError(f"{where}:{n}: a value that is not a number") from None
        if not all(np.isfinite(vals)):
            raise HanimError(f"{where}:{n}: a value that is not a finite number")
        rows.setdefault(name, []).append(vals)
    devices = []
    for name, vals in rows.items():
        a = np.array(vals)
        order = np.argsort(a[:, 0], kind="stable")
        a = a[order]
        t, keep = _times(a[:, 0] * t_scale, "s", f"{where} ({name})")
        a, t = a[keep], t[keep]
        d = DeviceLog(name, "", t, a[:, 1:4] * g_scale, a[:, 4:7] * a_scale)
        if has_mag:
            d.t_mag, d.mag = t, a[:, 7:10] * m_scale
        devices.append(d)
    if not devices:
        raise HanimError(f"{where}: no samples")
    return ImuLog(devices, where)


@dataclass
class OnClock:
    """Every device on one clock: ``t`` (N,) seconds from the log's start; ``gyr``, ``acc``, ``mag`` (N, D, 3)
    (NaN where a device is absent; ``mag`` NaN for a device without one); ``present`` (N, D); the
    devices' own orientations (N, D, 4) where they logged them (NaN elsewhere); ``shared`` whether the
    devices' own clocks were taken as one."""

    t: np.ndarray
    gyr: np.ndarray
    acc: np.ndarray
    mag: np.ndarray
    present: np.ndarray
    own: np.ndarray
    rate: float
    shared: bool


def _interp(t_grid: np.ndarray, t: np.ndarray, v: np.ndarray, gap: float) -> tuple[np.ndarray, np.ndarray]:
    """``v`` (N, k) at ``t`` linearly at ``t_grid``; NaN (and False) where the nearest samples on either side
    are more than ``gap`` apart or the grid is outside them."""
    out = np.full((len(t_grid), v.shape[1]), np.nan)
    if len(t) < 2:
        return out, np.zeros(len(t_grid), dtype=bool)
    i = np.clip(np.searchsorted(t, t_grid, side="right") - 1, 0, len(t) - 2)
    span = t[i + 1] - t[i]
    inside = (t_grid >= t[0]) & (t_grid <= t[-1]) & (span <= gap)
    u = np.clip((t_grid - t[i]) / span, 0.0, 1.0)[:, None]
    out[inside] = (v[i] + (v[i + 1] - v[i]) * u)[inside]
    return out, inside


def on_one_clock(log: ImuLog, rate: float | None = None) -> OnClock:
    """The log's devices resampled onto one uniform clock at ``rate`` Hz (default: the inertial rate, the
    median of the devices' own), over the time every device covers (module docstring)."""
    devs = [d for d in log.devices if len(d.t) >= 2]
    if not devs:
        raise HanimError(f"{log.source}: no device with inertial samples")
    starts = np.array([d.t[0] for d in devs])
    shared = bool(starts.max() - starts.min() < 1.0)
    offset = np.full(len(devs), starts.min()) if shared else starts
    own_rate = float(np.median([1.0 / np.median(np.diff(d.t)) for d in devs]))
    rate = float(rate or round(own_rate))
    if not 1.0 <= rate <= 2000.0:
        raise HanimError(f"{log.source}: a sample rate of {rate:g} Hz; expected 1 to 2000")
    begin = max(float(d.t[0] - o) for d, o in zip(devs, offset))
    end = min(float(d.t[-1] - o) for d, o in zip(devs, offset))
    if end - begin < 1.0:
        raise HanimError(f"{log.source}: the devices share less than a second of samples")
    n = int(np.floor((end - begin) * rate)) + 1
    t = begin + np.arange(n) / rate
    D = len(devs)
    gyr, acc, mag = (np.full((n, D, 3), np.nan) for _ in range(3))
    own = np.full((n, D, 4), np.nan)
    present = np.zeros((n, D), dtype=bool)
    for k, (d, o) in enumerate(zip(devs, offset)):
        g, ok = _interp(t, d.t - o, d.gyr, MAX_GAP)
        a, _ = _interp(t, d.t - o, d.acc, MAX_GAP)
        gyr[:, k], acc[:, k], present[:, k] = g, a, ok
        if len(d.t_mag) >= 2:
            mag[:, k], _ = _interp(t, d.t_mag - o, d.mag, max(MAX_GAP, 3.0 / rate, 0.5))
        if len(d.t_quat) >= 2:
            qi, okq = _interp(t, d.t_quat - o, quat.continuous(d.quat), MAX_GAP)
            qi[okq] = quat.normalize(qi[okq])
            own[:, k] = qi
    return OnClock(t - begin, gyr, acc, mag, present, own, rate, shared)
