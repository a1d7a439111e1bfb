"""MARG sensor simulator: raw data for the 15 sensors of the skeleton from a known motion.

A body motion is a set of joint-local rotations over time (the H-Anim
skeleton of :data:`~hanim_tools.skeleton.ANDY15`, X3D frame, identity =
default pose) plus a root translation. From it the simulator computes, per
sensor (one per segment, numbered like its joint):

* the true orientation (sensor-to-earth, ENU) — the segment's world
  orientation, mapped from the X3D world into ENU
  (:data:`~hanim_tools.quat.Q_ENU_FROM_X3D`: the wearer faces north), times
  the sensor's mounting rotation on its segment;
* the angular rate in the sensor frame, the specific force (linear
  acceleration minus gravity, from the sensor's position through the
  skeleton) and the local magnetic field (about 50 µT, inclination about
  60°, with an optional disturbance), all in the sensor frame;

then a sensor model (noise, bias, scale, misalignment, 12-bit quantisation
and saturation) turns them into raw counts. :class:`Recording` holds the
ground truth; :func:`udp_datagrams` cuts the raw stream into fixed-size
datagrams for either wire layout, as a serial adapter does.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from hanim_tools import quat
from hanim_tools.errors import HanimError
from hanim_tools.marg.calibration import FULL_SCALE, GRAVITY, MIDSCALE, Calibration, SensorCalibration, Triad, dumps
from hanim_tools.marg.frames import LAYOUTS, encode_compact, encode_frame, encode_sample
from hanim_tools.marg import gait
from hanim_tools.skeleton import ANDY15, ANDY15_OFFSETS, ANDY15_PARENTS, world_pose

__all__ = [
    "Motion",
    "SensorModel",
    "Recording",
    "MOTIONS",
    "builtin_motion",
    "motion_from_file",
    "smoothstep",
    "simulate",
    "udp_datagrams",
    "FIELD_UT",
    "DIP_DEG",
]

N_SENSORS = len(ANDY15)
FIELD_UT = 50.0
DIP_DEG = 60.0
_G_ENU = np.array([0.0, 0.0, -GRAVITY])

# Where each sensor sits on its segment (X3D segment frame, metres from the joint).
SENSOR_OFFSETS = np.array([
    (0.0, 0.0, 0.12),     # pelvis, on the belly
    (0.0, -0.2, 0.07),    # thighs, front, half way down
    (0.0, -0.2, 0.05),    # calves
    (0.0, -0.05, 0.08),   # feet, on the instep
    (0.0, -0.2, 0.07),
    (0.0, -0.2, 0.05),
    (0.0, -0.05, 0.08),
    (0.0, 0.25, 0.1),     # chest
    (0.0, 0.12, 0.1),     # forehead
    (0.05, -0.14, 0.0),   # upper arms, outside
    (0.04, -0.13, 0.0),   # forearms
    (0.0, -0.08, 0.03),   # hands, back
    (-0.05, -0.14, 0.0),
    (-0.04, -0.13, 0.0),
    (0.0, -0.08, 0.03),
])
_OFFSETS = np.array(ANDY15_OFFSETS)
_NUM = {s.joint: s.number for s in ANDY15}


@dataclass
class Motion:
    """A body motion: ``fn(t) -> (local (N, 15, 4), root (N, 3))`` and its length in seconds.

    ``local`` are joint-local rotations (w, x, y, z) in the X3D frame
    relative to the parent, identity = the H-Anim default pose; ``root`` is
    the root joint's translation from its default position, metres.
    ``offsets`` (15, 3) is the skeleton it moves (default Andy's);
    ``contact(t) -> (N, 2)`` says when the left and the right foot stand on the floor (the motions
    that move the root say it; the others stand still).
    """

    name: str
    duration: float
    fn: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]
    offsets: np.ndarray = field(default_factory=lambda: np.array(ANDY15_OFFSETS))
    contact: Callable[[np.ndarray], np.ndarray] | None = None


def smoothstep(x: np.ndarray) -> np.ndarray:
    """0 -> 1 smoothly (C2) for x in [0, 1], clamped outside."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * x * (x * (6 * x - 15) + 10)


_smooth = smoothstep


def _rot(axis, angle: np.ndarray) -> np.ndarray:
    angle = np.asarray(angle, dtype=float)
    return quat.from_axis_angle(np.broadcast_to(np.asarray(axis, float), (*angle.shape, 3)), angle)


def _still(t: np.ndarray):
    return quat.identity((len(t), N_SENSORS)), np.zeros((len(t), 3))


def _arm_raise(t: np.ndarray):
    """The thesis's test: the left arm raised 90° about -x (forward), held, lowered; 8 s period."""
    local, root = _still(t)
    tt = np.mod(t, 8.0)
    up = _smooth((tt - 1.0) / 2.0) - _smooth((tt - 5.0) / 2.0)
    local[:, _NUM["l_shoulder"]] = _rot((-1.0, 0.0, 0.0), up * np.pi / 2)
    return local, root


def _fast(t: np.ndarray):
    """Fast movements: sums of 0.7-2 Hz sinusoids on every limb and the trunk."""
    local, root = _still(t)
    rng = np.random.default_rng(12345)  # a fixed choreography
    for j in range(N_SENSORS):
        axis = rng.normal(size=3)
        f = rng.uniform(0.7, 2.0, size=2)
        a = np.deg2rad(rng.uniform(10, 25, size=2)) * (0.3 if j in (0, 7, 8) else 1.0)
        p = rng.uniform(0, 2 * np.pi, size=2)
        angle = a[0] * np.sin(2 * np.pi * f[0] * t + p[0]) + a[1] * np.sin(2 * np.pi * f[1] * t + p[1])
        local[:, j] = _rot(axis / np.linalg.norm(axis), angle)
    root[:, 0] = 0.1 * np.sin(2 * np.pi * 0.7 * t)
    root[:, 1] = 0.05 * np.sin(2 * np.pi * 1.9 * t)
    return local, root


_CAL_POSES = quat.normalize(np.random.default_rng(2024).normal(size=(24, 4)))
_CAL_POSES[0] = (1.0, 0.0, 0.0, 0.0)


def _calibration(t: np.ndarray):
    """For calibration: 2 s still, then 24 orientations of the whole body, each held 1 s
    and reached in a 1 s turn (50 s in all): a multi-position calibration."""
    local, root = _still(t)
    s = np.clip(t - 2.0, 0.0, None)
    k = np.minimum((s // 2.0).astype(int), len(_CAL_POSES) - 1)
    u = _smooth(np.mod(s, 2.0) - 1.0)  # hold for the first second, turn in the second
    nxt = np.minimum(k + 1, len(_CAL_POSES) - 1)
    local[:, 0] = quat.slerp(_CAL_POSES[k], _CAL_POSES[nxt], u)
    return local, root


MOTIONS: dict[str, tuple[Callable, float]] = {
    "still": (_still, 10.0),
    "arm-raise": (_arm_raise, 8.0),
    "walk": (None, 17.0),  # 12 m straight (marg.gait)
    "walk-turns": (None, 19.0),  # 3 m, a left turn, 3 m, a right turn, 3 m
    "crouch": (None, 8.0),
    "jump": (None, 6.0),
    "fast": (_fast, 10.0),
    "calibration": (_calibration, 50.0),
}
TURNS = gait.Path((("line", 3.0), ("arc", 1.5, 90.0), ("line", 3.0), ("arc", 1.5, -90.0), ("line", 3.0)))


def _gait_motion(name: str, duration: float, offsets: np.ndarray) -> Motion:
    """The motions that move the root, built for the skeleton ``offsets`` (:mod:`.gait`)."""
    if name == "walk":
        def make(t):
            return gait.walk(t, offsets)
    elif name == "walk-turns":
        def make(t):
            return gait.walk(t, offsets, path=TURNS)
    elif name == "crouch":
        def make(t):
            return gait.crouch(t, offsets)
    else:
        def make(t):
            return gait.jump(t, offsets)
    return Motion(name, duration, lambda t: make(np.asarray(t, dtype=float))[:2], np.asarray(offsets, float),
                  lambda t: make(np.asarray(t, dtype=float))[2])


def held(motion: Motion, hold: float) -> Motion:
    """The motion after ``hold`` seconds standing in its first pose."""
    def fn(t: np.ndarray):
        return motion.fn(np.maximum(np.asarray(t, dtype=float) - hold, 0.0))

    contact = None
    if motion.contact is not None:
        def contact(t):
            return motion.contact(np.maximum(np.asarray(t, dtype=float) - hold, 0.0))

    return Motion(motion.name, motion.duration + hold, fn, motion.offsets, contact)


def builtin_motion(name: str, offsets=None) -> Motion:
    """A built-in motion (:data:`MOTIONS`) on Andy's skeleton or the one ``offsets`` (15, 3) gives."""
    try:
        fn, duration = MOTIONS[name]
    except KeyError:
        raise HanimError(f"unknown motion {name!r}; built in: {', '.join(MOTIONS)}") from None
    off = np.array(ANDY15_OFFSETS if offsets is None else offsets, dtype=float)
    if fn is None:
        return _gait_motion(name, duration, off)
    return Motion(name, duration, fn, off)


def motion_from_file(text_or_npz, where: str) -> Motion:
    """A motion given as per-joint rotations over time.

    Accepts a dict (from JSON or an ``.npz``) with ``t`` (N,) seconds and
    ``rotations`` (N, 15, 4) joint-local quaternions (w, x, y, z), or
    ``joints``: {joint name: (N, 4)} for some joints; optional ``root``
    (N, 3) metres. Between samples the rotations are interpolated (slerp).
    """
    data = dict(text_or_npz)
    try:
        t = np.asarray(data["t"], dtype=float)
        if "rotations" in data:
            rots = np.asarray(data["rotations"], dtype=float)
        else:
            rots = quat.identity((len(t), N_SENSORS))
            for name, q in dict(data["joints"]).items():
                if name not in _NUM:
                    raise HanimError(f"{where}: unknown joint {name!r}")
                rots[:, _NUM[name]] = np.asarray(q, dtype=float)
        root = np.asarray(data.get("root", np.zeros((len(t), 3))), dtype=float)
    except (KeyError, TypeError, ValueError) as exc:
        raise HanimError(f"{where}: a motion needs 't' and 'rotations' (N, 15, 4) or 'joints'") from exc
    if t.ndim != 1 or len(t) < 2 or np.any(np.diff(t) <= 0):
        raise HanimError(f"{where}: 't' must be at least two increasing times")
    if rots.shape != (len(t), N_SENSORS, 4) or root.shape != (len(t), 3):
        raise HanimError(f"{where}: rotations must be ({len(t)}, 15, 4) and root ({len(t)}, 3)")
    rots = quat.normalize(rots)

    def fn(tq: np.ndarray):
        tq = np.clip(tq, t[0], t[-1])
        i = np.clip(np.searchsorted(t, tq) - 1, 0, len(t) - 2)
        u = (tq - t[i]) / (t[i + 1] - t[i])
        local = quat.slerp(rots[i], rots[i + 1], np.broadcast_to(u[:, None], (len(tq), N_SENSORS)))
        rt = root[i] + (root[i + 1] - root[i]) * u[:, None]
        return local, rt

    return Motion(where, float(t[-1] - t[0]), lambda tq: fn(tq + t[0]))


def forward_kinematics(local: np.ndarray, root: np.ndarray, offsets=None) -> tuple[np.ndarray, np.ndarray]:
    """World orientations (N, 15, 4) and joint positions (N, 15, 3), X3D frame, for the skeleton's
    ``offsets`` (default Andy's)."""
    off = _OFFSETS if offsets is None else np.asarray(offsets, dtype=float)
    places = np.broadcast_to(off, (len(local), N_SENSORS, 3)).copy()
    places[:, 0] = off[0] + root
    return world_pose(local, places, ANDY15_PARENTS)


@dataclass
class SensorModel:
    """The errors of the simulated sensors (all drawn from ``seed``).

    Noise standard deviations per sample; scale and misalignment errors as
    fractions; bias in counts (gyro bias also adds ``gyro_bias`` rad/s).
    """

    gyro_noise: float = 0.005  # rad/s
    acc_noise: float = 0.02  # m/s²
    mag_noise: float = 0.15  # µT
    scale_error: float = 0.03
    misalignment: float = 0.01
    bias_counts: float = 30.0
    gyro_bias: float = 0.01  # rad/s
    mount: str = "random"  # 'random' (up to 20° per axis; the root sensor without yaw) or 'none'
    seed: int = 0

    def draw(self) -> tuple[Calibration, np.ndarray]:
        """True per-sensor calibrations (what a perfect fit would find) and mounting rotations."""
        rng = np.random.default_rng(self.seed)
        sensors = {}
        for j in range(N_SENSORS):
            triads = {}
            for kind in ("gyr", "acc", "mag"):
                nominal = FULL_SCALE[kind] / MIDSCALE
                E = np.eye(3) + np.diag(rng.uniform(-self.scale_error, self.scale_error, 3))
                off = rng.uniform(-self.misalignment, self.misalignment, (3, 3))
                E = E + (off + off.T) / 2 * (1 - np.eye(3))  # symmetric: identifiable by an ellipsoid fit
                bias = MIDSCALE + rng.uniform(-self.bias_counts, self.bias_counts, 3)
                triads[kind] = Triad(bias, nominal * np.linalg.inv(E))
            sensors[j] = SensorCalibration(**triads)
        if self.mount == "none":
            mounts = quat.identity((N_SENSORS,))
        else:
            mounts = quat.from_rotvec(rng.uniform(-np.deg2rad(20), np.deg2rad(20), (N_SENSORS, 3)))
            # The root sensor is the heading reference of the pose calibration: worn facing
            # forward, tilted (a pitch after a roll) but not turned about the vertical.
            pitch, roll = rng.uniform(-np.deg2rad(15), np.deg2rad(15), 2)
            mounts[0] = quat.multiply(quat.from_axis_angle([1.0, 0.0, 0.0], pitch),
                                      quat.from_axis_angle([0.0, 0.0, 1.0], roll))
        return Calibration(sensors, source=f"hanim-sim sensor model, seed {self.seed}"), mounts


@dataclass
class Recording:
    """A simulated recording: ground truth and raw counts, sampled at ``rate_hz``."""

    t: np.ndarray  # (N,) s
    rate_hz: float
    q_sensor: np.ndarray  # (N, 15, 4) sensor-to-earth, ENU
    q_segment: np.ndarray  # (N, 15, 4) segment-to-world, X3D frame
    q_local: np.ndarray  # (N, 15, 4) joint-local, X3D frame
    gyr: np.ndarray  # (N, 15, 3) rad/s, sensor frame (true)
    acc: np.ndarray  # (N, 15, 3) m/s², sensor frame (true specific force)
    mag: np.ndarray  # (N, 15, 3) µT, sensor frame (true)
    counts: np.ndarray  # (N, 15, 9) raw counts
    saturated: np.ndarray  # (N, 15) bool
    mounts: np.ndarray  # (15, 4)
    calibration: Calibration
    motion: str = ""
    meta: dict = field(default_factory=dict)
    positions: np.ndarray | None = None  # (N, 15, 3) each joint's place in the world, metres (the floor y = 0)
    contact: np.ndarray | None = None  # (N, 2) the left and the right foot standing on the floor
    offsets: np.ndarray | None = None  # (15, 3) the skeleton's default-pose joint offsets

    def save(self) -> dict[str, np.ndarray]:
        """Arrays for ``np.savez`` (the truth file)."""

        cal = dumps(Calibration(self.calibration.sensors, created="simulated", source=self.calibration.source))
        return {
            "t": self.t, "rate_hz": np.array(self.rate_hz), "q_sensor": self.q_sensor,
            "q_segment": self.q_segment, "q_local": self.q_local, "gyr": self.gyr, "acc": self.acc,
            "mag": self.mag, "counts": self.counts, "mounts": self.mounts,
            "joints": np.array([s.joint for s in ANDY15]), "motion": np.array(self.motion),
            "calibration": np.array(cal), "meta": np.array(json.dumps(self.meta)),
            "positions": self.positions, "contact": self.contact, "offsets": self.offsets,
        }


def simulate(motion: Motion, *, rate_hz: float = 100.0, duration: float | None = None, start: float = 0.0,
             model: SensorModel | None = None, field_ut: float = FIELD_UT, dip_deg: float = DIP_DEG,
             disturbance: tuple[float, float, tuple[float, float, float]] | None = None) -> Recording:
    """Simulate ``duration`` seconds (default: the motion's) from time ``start``.

    ``disturbance``: (start s, end s, (x, y, z) µT added in ENU), e.g. a
    magnet nearby, ramped in and out over 0.5 s.
    """
    model = model or SensorModel()
    duration = motion.duration if duration is None else duration
    n = max(1, int(round(duration * rate_hz)))
    t = start + np.arange(n) / rate_hz
    h = 1e-3

    def sample(tt):
        local, root = motion.fn(tt)
        world, pos = forward_kinematics(local, root, motion.offsets)
        return local, world, pos

    local, world, pos = sample(t)
    _, world_m, pos_m = sample(t - h)
    _, world_p, pos_p = sample(t + h)
    cal, mounts = model.draw()

    def sensor_state(world_x3d, joint_pos):
        q = quat.multiply(quat.enu_from_x3d(world_x3d), mounts[None])
        p = joint_pos + quat.rotate(world_x3d, SENSOR_OFFSETS[None])
        return q, quat.rotate(quat.Q_ENU_FROM_X3D, p)

    q, p = sensor_state(world, pos)
    qm, pm = sensor_state(world_m, pos_m)
    qp, pp = sensor_state(world_p, pos_p)
    # Body-frame angular rate from the orientation change over 2h.
    gyr = quat.to_rotvec(quat.multiply(quat.conjugate(qm), qp)) / (2 * h)
    acc_world = (pp - 2 * p + pm) / (h * h)
    acc = quat.rotate(quat.conjugate(q), acc_world - _G_ENU)
    dip = np.deg2rad(dip_deg)
    b = np.broadcast_to(field_ut * np.array([0.0, np.cos(dip), -np.sin(dip)]), (n, 3)).copy()
    if disturbance is not None:
        d0, d1, vec = disturbance
        ramp = _smooth((t - d0) / 0.5) - _smooth((t - d1 + 0.5) / 0.5)
        b = b + ramp[:, None] * np.asarray(vec, dtype=float)
    mag = quat.rotate(quat.conjugate(q), b[:, None, :])
    rng = np.random.default_rng(model.seed + 1 + int(start * 1000))
    counts = np.empty((n, N_SENSORS, 9))
    for j in range(N_SENSORS):
        c = cal[j]
        for k, (kind, value, noise) in enumerate((("gyr", gyr, model.gyro_noise), ("acc", acc, model.acc_noise),
                                                  ("mag", mag, model.mag_noise))):
            tri = getattr(c, kind)
            v = value[:, j] + rng.normal(0.0, noise, (n, 3))
            if kind == "gyr":
                v = v + model.gyro_bias * np.array([1.0, -0.5, 0.7])
            counts[:, j, 3 * k:3 * k + 3] = v @ np.linalg.inv(tri.matrix).T + tri.bias
    counts = np.rint(counts)
    saturated = ((counts < 0) | (counts > 4095)).any(axis=2)
    counts = np.clip(counts, 0, 4095).astype(np.int64)
    meta = {"field_ut": field_ut, "dip_deg": dip_deg, "disturbance": disturbance, "start": start,
            "sensor_model": model.__dict__}
    contact = motion.contact(t) if motion.contact is not None else np.ones((n, 2), dtype=bool)
    return Recording(t, float(rate_hz), q, world, local, gyr, acc, mag, counts, saturated, mounts, cal,
                     motion.name, meta, pos, contact, np.asarray(motion.offsets, dtype=float))


def _split(stream: bytes, buffered: bytearray, packet_size: int) -> list[bytes]:
    buffered += stream
    out = []
    if packet_size <= 0:
        out.append(bytes(buffered))
        buffered.clear()
        return out
    while len(buffered) >= packet_size:
        out.append(bytes(buffered[:packet_size]))
        del buffered[:packet_size]
    return out


class Adapters:
    """Serial adapters: turn per-step samples into datagrams of a fixed size.

    ``layout`` 'sensor': one adapter (and port offset) per sensor, each
    stream of 21-byte samples; 'frame': one adapter carrying 15-channel
    frames. ``packet_size`` 0 sends each sample or frame as one datagram.
    """

    def __init__(self, layout: str, packet_size: int, sensors: list[int]) -> None:
        if layout not in LAYOUTS:
            raise HanimError(f"layout must be one of {', '.join(LAYOUTS)}, got {layout!r}")
        self.layout = layout
        self.packet_size = packet_size
        self.sensors = sensors
        self._buf: dict[int, bytearray] = {}

    def step(self, counter: int, counts: np.ndarray, saturated: np.ndarray) -> list[tuple[int, bytes]]:
        """Datagrams (port offset, bytes) for one sample instant; counts (15, 9)."""
        out = []
        if self.layout == "frame":
            frame = encode_frame(counter, {j: counts[j] for j in self.sensors},
                                 {j: int(saturated[j]) for j in self.sensors})
            out.extend((0, d) for d in _split(frame, self._buf.setdefault(0, bytearray()), self.packet_size))
        else:
            for j in self.sensors:
                s = (encode_compact(counter, counts[j]) if self.layout == "compact"
                     else encode_sample(j, counter, counts[j], int(saturated[j])))
                out.extend((j, d) for d in _split(s, self._buf.setdefault(j, bytearray()), self.packet_size))
        return out


def udp_datagrams(rec: Recording, layout: str = "sensor", packet_size: int = 42,
                  sensors: list[int] | None = None, counter0: int = 0):
    """Yield (sample index, [(port offset, datagram), ...]) for a recording."""
    ad = Adapters(layout, packet_size, list(range(N_SENSORS)) if sensors is None else sensors)
    for i in range(len(rec.t)):
        yield i, ad.step((counter0 + i) & 0xFFFF, rec.counts[i], rec.saturated[i])
