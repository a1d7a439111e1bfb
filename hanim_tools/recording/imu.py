"""Logs of commercial IMUs (x-io's folder of CSV files per device, or the generic CSV of
:mod:`hanim_tools.marg.imu_log`) made into motion as a raw recording is: each device put on the joint its
name says (or a map's), fused offline (VQF looking ahead), a full reset in the log's standing start, the
body (the sensors it has drive their joints; the others follow docs/body.md's rules), a clip to export,
view or replay.

Against what the log itself holds (:class:`ImuReport`): the angle between each device's fused orientation
and the device's own onboard one (``Quaternion.csv``), the knees' flexion range, and the feet's height
while they stand.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hanim_tools import jsonin
from hanim_tools import files, quat
from hanim_tools.errors import HanimError
from hanim_tools.marg.estimators import estimate_orientation
from hanim_tools.marg.imu_log import DeviceLog, ImuLog, on_one_clock, parse_generic_csv, parse_xio_csv
from hanim_tools.motion.clip import Clip
from hanim_tools.motion.proportions import BodyDescription
from hanim_tools.motion.retarget import canonical
from hanim_tools.skeleton import ANDY15_NAMES, ANDY15_PARENTS, to_hanim11

__all__ = ["read_imu_log", "looks_like_imu_csv", "is_imu_log", "device_joints", "ImuOptions", "ImuReport",
           "imu_clip", "AXES"]

log = logging.getLogger(__name__)

_XIO_DEVICE = re.compile(r"^(?P<name>.*?)\s+(?P<serial>[0-9A-Fa-f]{6,16})\s+\((?P<iface>[^)]*)\)$")
AXES = {"+x": (1, 0, 0), "-x": (-1, 0, 0), "+y": (0, 1, 0), "-y": (0, -1, 0), "+z": (0, 0, 1), "-z": (0, 0, -1)}
MAX_FILE = 256 * 1024 * 1024


def looks_like_imu_csv(head: bytes) -> bool:
    """Whether a file's first line is the generic IMU CSV's header."""
    line = head.lstrip(b"\xef\xbb\xbf").split(b"\n", 1)[0].lower()
    return b"time" in line and b"sensor" in line and b"gyro_x" in line


def is_imu_log(path) -> bool:
    """Whether ``path`` is an x-io log: a folder of device folders with ``Inertial.csv``, or one device's."""
    p = Path(path)
    if not p.is_dir():
        return False
    return (p / "Inertial.csv").is_file() or any((d / "Inertial.csv").is_file() for d in p.iterdir() if d.is_dir())


def _device(folder: Path) -> DeviceLog:
    m = _XIO_DEVICE.match(folder.name)
    name, serial = (m.group("name"), m.group("serial")) if m else (folder.name, "")
    where = f"{folder.name}/Inertial.csv"
    t, gyr, acc = parse_xio_csv(files.read_text(folder / "Inertial.csv", "IMU log", MAX_FILE), "inertial", where)
    d = DeviceLog(name, serial, t, gyr, acc)
    if (folder / "Magnetometer.csv").is_file():
        d.t_mag, d.mag = parse_xio_csv(files.read_text(folder / "Magnetometer.csv", "IMU log", MAX_FILE),
                                       "magnetometer", f"{folder.name}/Magnetometer.csv")
    if (folder / "Quaternion.csv").is_file():
        d.t_quat, d.quat = parse_xio_csv(files.read_text(folder / "Quaternion.csv", "IMU log", MAX_FILE),
                                         "quaternion", f"{folder.name}/Quaternion.csv")
    command = folder / "Command.json"
    if command.is_file():  # the name the device was given, where the folder's differs
        try:
            for item in jsonin.loads(files.read_text(command, "IMU log", 1 << 20)):
                ping = item.get("ping") if isinstance(item, dict) else None
                if isinstance(ping, dict) and isinstance(ping.get("sn"), str):
                    d.serial = d.serial or ping["sn"][:32]
        except (ValueError, RecursionError, AttributeError):
            log.warning("%s: Command.json is not the JSON x-io writes; the folder's name is used", folder.name)
    return d


def read_imu_log(path) -> ImuLog:
    """An x-io log folder (or one device's folder), or a generic IMU CSV file."""
    p = Path(path)
    if p.is_dir():
        if (p / "Inertial.csv").is_file():
            return ImuLog([_device(p)], p.name)
        folders = sorted(d for d in p.iterdir() if d.is_dir() and (d / "Inertial.csv").is_file())
        if not folders:
            raise HanimError(f"{p}: no device folders with an Inertial.csv (an x-io log)")
        if len(folders) > 64:
            raise HanimError(f"{p}: {len(folders)} device folders; at most 64 are read")
        return ImuLog([_device(d) for d in folders], p.name)
    return parse_generic_csv(files.read_text(p, "IMU log", MAX_FILE), files.display_name(p))


def device_joints(logged: ImuLog, mapping: dict[str, str] | None = None) -> list[int | None]:
    """Each device's joint number (the thesis's 15; None: not used): a map's entry for its name (or serial),
    else its name read as a joint's (``Left Upper Leg`` -> l_hip, ``pelvis`` -> HumanoidRoot, through
    :func:`hanim_tools.motion.retarget.canonical`). Two devices on one joint is an error."""
    mapping = {k.lower(): v for k, v in (mapping or {}).items()}
    out: list[int | None] = []
    taken: dict[int, str] = {}
    for d in logged.devices:
        want = mapping.get(d.name.lower()) or (mapping.get(d.serial.lower()) if d.serial else None)
        if want:
            joint = to_hanim11(want)
        elif to_hanim11(d.name) in ANDY15_NAMES:  # named by its joint
            joint = to_hanim11(d.name)
        else:
            joint = canonical(re.sub(r"\s+", "", d.name.title())) or canonical(d.name)
        if joint not in ANDY15_NAMES:
            if want:
                raise HanimError(f"the map puts {d.name} on {want!r}, which is not one of the 15 joints "
                                 f"({', '.join(ANDY15_NAMES)})")
            log.warning("%s: %s is on no joint the body has (name it in a map: --map 'DEVICE=joint')",
                        logged.source, d.name)
            out.append(None)
            continue
        k = ANDY15_NAMES.index(joint)
        if k in taken:
            raise HanimError(f"{logged.source}: {d.name} and {taken[k]} are both on {joint}; map one elsewhere")
        taken[k] = d.name
        out.append(k)
    if not taken:
        raise HanimError(f"{logged.source}: no device is on a joint of the body (name them in a map)")
    return out


@dataclass
class ImuOptions:
    """How a log becomes motion: the device -> joint ``mapping``, the reset's time (None: the log's standing
    start), the pelvis sensor's forward axis (:data:`AXES`; x-io's examples wear it with z backward), the
    estimator, the clock's rate (None: the devices'), the performer's body."""

    mapping: dict[str, str] = field(default_factory=dict)
    reset_at: float | None = None
    forward: str = "-z"
    estimator: str = "vqf-offline"
    rate: float | None = None
    body: BodyDescription | None = None
    report: "ImuReport | None" = None


@dataclass
class ImuReport:
    """What the log says of the result, per device (by name): its joint; the RMS and 95th percentile angle (°)
    between its fused turn since the reset and its own onboard orientation's turn since then (what the body
    uses: a full reset takes each sensor as it is then); the two estimates' heading apart at the reset and
    their inclination apart (median), in the same earth frame (a magnetometer disturbed near the floor
    puts a constant heading between them, which the reset removes). Then the knees' flexion range (°, min
    and max) and the feet's height in stance (median and 95th percentile, m)."""

    joints: dict[str, str] = field(default_factory=dict)
    own_rms: dict[str, float] = field(default_factory=dict)
    own_p95: dict[str, float] = field(default_factory=dict)
    heading_apart: dict[str, float] = field(default_factory=dict)
    inclination_apart: dict[str, float] = field(default_factory=dict)
    knee_flexion: dict[str, tuple[float, float]] = field(default_factory=dict)
    stance_height: tuple[float, float] = (float("nan"), float("nan"))
    shared_clock: bool = True
    rate: float = 0.0
    reset_at: float = 0.0

    def lines(self) -> list[str]:
        out = [f"{self.rate:g} Hz on {'the devices shared clock' if self.shared_clock else 'each device from its start'}"
               f", reset at {self.reset_at:.2f} s"]
        for n, j in self.joints.items():
            nan = float("nan")
            out.append(f"{n} -> {j}: its turn since the reset {self.own_rms.get(n, nan):.1f} deg RMS from its own "
                       f"orientation's (p95 {self.own_p95.get(n, nan):.1f}); heading apart at the reset "
                       f"{self.heading_apart.get(n, nan):.1f}, inclination {self.inclination_apart.get(n, nan):.1f}")
        for side, (lo, hi) in self.knee_flexion.items():
            out.append(f"{side} knee flexion {lo:.0f} to {hi:.0f} deg")
        out.append(f"feet in stance {100 * self.stance_height[0]:.1f} cm above the floor (p95 "
                   f"{100 * self.stance_height[1]:.1f})")
        return out


def _fill(x: np.ndarray) -> np.ndarray:
    """NaN rows held from the row before (the first ones from the first valid)."""
    ok = np.isfinite(x).all(axis=1)
    if not ok.any():
        return x
    idx = np.where(ok, np.arange(len(x)), -1)
    idx = np.maximum.accumulate(idx)
    idx[idx < 0] = int(np.flatnonzero(ok)[0])
    return x[idx]


def imu_clip(path, options: ImuOptions | None = None) -> Clip:
    """The log as the body's motion, from its reset on; ``options.report`` is filled in (:class:`ImuReport`)."""
    from hanim_tools.recording.raw import solve_fused, still_instant

    o = options or ImuOptions()
    if o.forward not in AXES:
        raise HanimError(f"the pelvis sensor's forward axis must be one of {', '.join(AXES)}, got {o.forward!r}")
    logged = read_imu_log(path)
    joints = device_joints(logged, o.mapping)
    clock = on_one_clock(logged, o.rate)
    n, fs = len(clock.t), clock.rate
    S = len(ANDY15_NAMES)
    quats = np.tile(quat.identity(), (n, S, 1))
    present = np.zeros((n, S), dtype=bool)
    speed = np.full((n, S), np.nan)
    force = np.full((n, S, 3), np.nan)
    fused: dict[int, np.ndarray] = {}
    turn = quat.arc(np.array([0.0, 0.0, 1.0]), np.array(AXES[o.forward], dtype=float))
    for d, (dev, j) in enumerate(zip(logged.devices, joints)):
        if j is None:
            continue
        have = clock.present[:, d]
        g, a = _fill(clock.gyr[:, d]), _fill(clock.acc[:, d])
        m = _fill(clock.mag[:, d])
        if not np.isfinite(m).all():
            raise HanimError(f"{logged.source}: {dev.name} has no magnetometer samples (its heading is unknown)")
        q = estimate_orientation(g, a, m, rate_hz=fs, estimator=o.estimator)
        fused[d] = q
        qs = q if j != 0 else quat.multiply(q, turn)  # the root sensor's forward is the body's heading
        quats[:, j] = qs
        present[:, j] = have
        speed[have, j] = np.linalg.norm(g[have], axis=1)
        force[have, j] = quat.rotate(q[have], a[have])
    if o.reset_at is None:
        r = still_instant(speed, present, fs)
        if r is None:
            raise HanimError(f"{logged.source}: no second in which every device keeps still (the standing start "
                             "for the reset); say when the performer stood in the default pose with --reset-at")
    else:
        if not np.isfinite(o.reset_at) or not 0 <= o.reset_at <= clock.t[-1]:
            raise HanimError(f"--reset-at {o.reset_at:g} s is outside the log (0 to {clock.t[-1]:.2f} s)")
        r = int(round(o.reset_at * fs))
    got = solve_fused(quats, present, speed, force, fs, r, o.body)
    report = ImuReport(rate=fs, shared_clock=clock.shared, reset_at=r / fs)
    for d, q in fused.items():
        name = logged.devices[d].name
        report.joints[name] = ANDY15_NAMES[joints[d]]
        own = clock.own[r:, d]
        ok = np.isfinite(own).all(axis=1)
        if ok.any() and ok[0]:
            # the sensor's turn since the reset, in its own frame, by each estimate
            mine = quat.multiply(quat.conjugate(q[r]), q[r:][ok])
            theirs = quat.multiply(quat.conjugate(own[0]), own[ok])
            ang = np.degrees(quat.angle_between(mine, theirs))
            report.own_rms[name] = float(np.sqrt(np.mean(ang ** 2)))
            report.own_p95[name] = float(np.percentile(ang, 95))
            e = quat.canonical(quat.multiply(q[r:][ok], quat.conjugate(own[ok])))  # earth frame: q own^-1
            report.heading_apart[name] = float(np.degrees(2 * np.arctan(abs(e[0, 3] / e[0, 0]))))
            report.inclination_apart[name] = float(np.median(np.degrees(
                2 * np.arccos(np.clip(np.sqrt(e[:, 0] ** 2 + e[:, 3] ** 2), 0.0, 1.0)))))
    J = {nm: k for k, nm in enumerate(ANDY15_NAMES)}
    for side in "lr":
        knee = J[f"{side}_knee"]
        if present[:, knee].any() and present[:, J[f"{side}_hip"]].any():
            # flexion: the shank's turn from the thigh about the side axis, positive bending back
            rel = got.local[:, knee]
            rv = quat.to_rotvec(rel)
            flex = np.degrees(rv[:, 0])
            report.knee_flexion[side] = (float(flex.min()), float(flex.max()))
    heights = _stance_heights(got)
    if heights.size:
        report.stance_height = (float(np.median(heights)), float(np.percentile(heights, 95)))
    o.report = report
    for line in report.lines():
        log.info("%s: %s", logged.source, line)
    rest = got.body.rest_root
    m = len(got.local)
    return Clip(list(ANDY15_NAMES), list(ANDY15_PARENTS), fs, np.arange(m) / fs, quat.canonical(got.local),
                got.root - rest, rest)


def _stance_heights(got) -> np.ndarray:
    """Each standing foot's lowest sole point's height above the floor (m), over the solved frames."""
    from hanim_tools.motion.evaluate import sole_places
    from hanim_tools.skeleton import sole_points

    J = {nm: k for k, nm in enumerate(ANDY15_NAMES)}
    off = got.body.offsets
    places = sole_places(got.local, got.root, ANDY15_PARENTS, off, (J["l_ankle"], J["r_ankle"]), sole_points(off))
    return np.abs(places[:, :, 1][np.asarray(got.contact, dtype=bool)])
