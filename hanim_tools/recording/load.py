"""Motion files by their content: a frame recording or a raw sensor recording (MCAP), captured motion (BVH,
retargeted onto the humanoid it will move), a raw MARG byte stream or hanim-sim ground truth (.npz) as a clip."""

from __future__ import annotations

import io
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hanim_tools import jsonin
from hanim_tools import files
from hanim_tools.errors import HanimError
from hanim_tools.export import WRITERS
from hanim_tools.formats import Reader, Registry
from hanim_tools.marg.calibration import Calibration
from hanim_tools.motion.bvh_reader import looks_like_bvh, parse_bvh
from hanim_tools.motion.clip import Clip
from hanim_tools.motion.proportions import BodyDescription
from hanim_tools.recording.mcap_io import clip_of, kind_of, read

__all__ = ["load_clip", "is_motion", "motion_humanoid", "MOTION", "load_motion", "captured_motion", "MCAP_MAGIC", "RawOptions", "BvhOptions", "read_bvh",
           "read_mapping"]

log = logging.getLogger(__name__)

MCAP_MAGIC = b"\x89MCAP0\r\n"


@dataclass
class RawOptions:
    """How a raw sensor recording becomes motion (:func:`hanim_tools.recording.raw.raw_clip`)."""

    calibration: Calibration | None = None
    estimator: str = "vqf-offline"
    reset_at: float | None = None
    body: BodyDescription | None = None
    rate: float | None = None


@dataclass
class BvhOptions:
    """How captured motion (BVH) goes onto a humanoid (:func:`hanim_tools.motion.retarget.retarget`): the
    file's ``unit`` (None: by the stated rule), a ``mapping`` of humanoid joints to the file's, the rest
    ``reference``; ``report`` is filled in with what was matched, dropped and inferred."""

    unit: str | None = None
    mapping: dict[str, str] = field(default_factory=dict)
    reference: str | int = "auto"
    report: object | None = None


def read_mapping(items: list[str]) -> dict[str, str]:
    """``--map`` values as one mapping of humanoid joints to a clip's: ``JOINT=CLIP_JOINT`` pairs, or JSON
    files of an object of them."""

    out: dict[str, str] = {}
    for item in items:
        a, sep, b = item.partition("=")
        if sep:
            if not a or not b:
                raise HanimError(f"--map expects JOINT=CLIP_JOINT or a file, got {item!r}")
            out[a] = b
            continue
        text = files.read_text(item, "joint map", limit=1 << 20)
        try:
            data = jsonin.loads(text)
        except (ValueError, RecursionError) as exc:
            raise HanimError(f"{item}: not a JSON joint map: {exc}") from None
        if not isinstance(data, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in data.items()):
            raise HanimError(f"{item}: a joint map is a JSON object of humanoid joint names to the clip's")
        out.update(data)
    return out


def read_bvh(path: str):
    """A BVH file as a :class:`~hanim_tools.motion.bvh_reader.Bvh` (one line naming the file and line when
    it is not one)."""
    return parse_bvh(files.read_text(path, "motion"), files.display_name(path))


@dataclass
class _Request:
    performer: str | None
    uncalibrated: bool
    raw: RawOptions
    onto: object
    bvh: BvhOptions
    imu: object


def _read_truth(path: str, r: _Request) -> Clip:
    data = files.read_bytes(path, "ground truth")
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as npz:
            # the arrays the clip takes, each decompressed when it is read: all of an hour's (the sensors'
            # counts and orientations too) were 1.4 GB, and export peaked at 1.65 GB
            return Clip.from_truth(npz)
    except ValueError as exc:
        raise HanimError(f"{path}: not readable ground truth: {exc}") from None


def _read_mcap(path: str, r: _Request) -> Clip:
    if kind_of(path) == "sensors":
        return _raw(path, r.raw)
    return clip_of(read(path, sensors=False), r.performer, uncalibrated=r.uncalibrated)


def _read_imu(path: str, r: _Request) -> Clip:
    from hanim_tools.recording.imu import imu_clip

    return imu_clip(path, r.imu or _imu_from(r.raw))


def _is_imu_csv(path: str, head: bytes) -> bool:
    from hanim_tools.recording.imu import looks_like_imu_csv

    return looks_like_imu_csv(head)


def _is_imu_folder(path: str, head: bytes) -> bool:
    from hanim_tools.recording.imu import is_imu_log

    return is_imu_log(path)


def _read_raw_stream(path: str, r: _Request) -> Clip:
    from hanim_tools.recording.raw import NoSamples

    try:
        return _raw(path, r.raw)
    except NoSamples:
        raise HanimError(f"{path}: not a motion file this project reads ({', '.join(r.name for r in MOTION.readers)})"
                         ) from None


# The motion registry (hanim_tools.formats, the one kind of table the scenes' files.SCENES is too): readers
# by content, read(path, request) -> Clip, in the order they are tried (a raw MARG byte stream has no
# signature: it is last); writers by extension, hanim_tools.export's.
MOTION = Registry("motion", [
    Reader("x-io IMU log folder", _is_imu_folder, _read_imu),
    Reader("BVH", lambda path, head: looks_like_bvh(head), lambda path, r: _bvh(path, r.onto, r.bvh)),
    Reader("generic IMU CSV", _is_imu_csv, _read_imu),
    Reader("MCAP recording", lambda path, head: head[:8] == MCAP_MAGIC, _read_mcap),
    Reader("hanim-sim ground truth (.npz)", lambda path, head: head[:2] == b"PK", _read_truth),
    Reader("raw MARG byte stream", lambda path, head: True, _read_raw_stream),
], list(WRITERS))


MOTION_EXTENSIONS = (".mcap", ".npz", ".bvh", ".csv", ".raw")  # what a motion file is named, content aside


def is_motion(path: str) -> bool:
    """Whether ``path`` is motion (a recording, BVH, an IMU log, ground truth) rather than a humanoid: by
    its content as :data:`MOTION`'s readers tell it, or by a motion file's extension (a raw MARG byte
    stream has no signature; a damaged recording still gets the motion readers' own error)."""
    if Path(path).is_dir():
        return MOTION.readers[0].sniff(path, b"")
    with files.open_binary(path, "file") as f:  # one line now if it cannot be read at all
        head = f.read(256)
    return Path(path).suffix.lower() in MOTION_EXTENSIONS or any(r.sniff(path, head) for r in MOTION.readers[1:-1])


def load_clip(path: str, performer: str | None = None, *, uncalibrated: bool = False,
              raw: RawOptions | None = None, onto=None, bvh: BvhOptions | None = None, imu=None) -> Clip:
    """A motion file as a clip, its format (:data:`MOTION`'s readers) told by its content, never its extension:
    a frame recording (of one performer: ``performer``, default the first; its frames before the first full
    reset left out unless ``uncalibrated``), a raw sensor recording (fused and solved as ``raw`` says),
    captured motion (BVH, retargeted onto the humanoid ``onto``: a rebased humanoid in the local layout,
    default the bundled Andy; as ``bvh`` says), a log of commercial IMUs (an x-io folder, the generic IMU CSV:
    fused and solved as ``imu`` (:class:`~hanim_tools.recording.imu.ImuOptions`) says), or ground truth."""
    request = _Request(performer, uncalibrated, raw or RawOptions(), onto, bvh or BvhOptions(), imu)
    head = b""
    if not Path(path).is_dir():
        with files.open_binary(path, "recording") as f:
            head = f.read(256)
    return MOTION.reader(path, head).read(path, request)  # the raw stream takes anything


def _imu_from(raw: RawOptions):
    from hanim_tools.recording.imu import ImuOptions

    estimator = raw.estimator if raw.estimator in ("vqf-offline", "vqf") else "vqf-offline"
    return ImuOptions(reset_at=raw.reset_at, estimator=estimator, body=raw.body, rate=raw.rate)


def served_recording(path: str):
    """What hanim-replay serves from ``path``: a frame recording as recorded; captured motion, an IMU log
    or hanim-sim's truth as frames on Andy's joints; ``None`` for a raw sensor recording (its datagrams
    go to a server's sensor ports instead)."""
    from hanim_tools.recording.imu import is_imu_log
    from hanim_tools.recording.replay import recording_of_clip, shown_name

    if not is_imu_log(path):
        with files.open_binary(path, "recording") as f:
            mcap = f.read(8) == MCAP_MAGIC
        if mcap:
            return None if kind_of(path) == "sensors" else read(path)
    return recording_of_clip(load_clip(path), shown_name(path))


def motion_humanoid(path: str | None = None):
    """The humanoid motion is put on: the file at ``path`` (default the bundled Andy), rebased to the local
    layout (each joint's translation from its parent), as the exporters and the viewer take it."""
    from hanim_tools.humanoid.rebase import RebaseOptions, rebase

    return rebase(files.read_humanoid(path or files.bundled_model()), RebaseOptions(layout="local"))


def _bvh(path: str, onto, o: BvhOptions) -> Clip:
    from hanim_tools.motion.retarget import retarget, target_of

    if onto is None:
        onto = motion_humanoid()
    clip, report = retarget(read_bvh(path), target_of(onto), mapping=o.mapping, unit=o.unit, reference=o.reference)
    o.report = report
    for line in report.lines():
        log.info("%s: %s", files.display_name(path), line)
    return clip


def _raw(path: str, o: RawOptions) -> Clip:
    from hanim_tools.recording.raw import raw_clip

    return raw_clip(path, o.calibration, estimator=o.estimator, reset_at=o.reset_at, body=o.body, rate=o.rate)


def load_motion(spec: str, body: BodyDescription | None = None, bvh: BvhOptions | None = None):
    """What the simulator plays (a :class:`hanim_tools.marg.sim.Motion`): a built-in motion or a motion file
    (per-joint rotations as .npz or JSON, or captured motion as BVH: :func:`captured_motion`), on a
    performer of ``body``'s proportions (default Andy's)."""

    from hanim_tools.marg import sim

    offsets = None if body is None else body.offsets()
    if spec in sim.MOTIONS:
        return sim.builtin_motion(spec, offsets)
    path = Path(spec)
    if not path.exists():
        raise HanimError(f"{spec}: no such motion (built in: {', '.join(sim.MOTIONS)}) and no such file")
    with files.open_binary(path, "motion") as f:
        head = f.read(64)
    if looks_like_bvh(head):
        return captured_motion(path, offsets, bvh)
    try:
        if path.suffix == ".npz":
            with np.load(io.BytesIO(files.read_bytes(path, "motion"))) as data:
                return sim.motion_from_file({k: data[k] for k in data.files}, path.name)
        return sim.motion_from_file(jsonin.loads(files.read_text(path, "motion")), path.name)
    except (OSError, ValueError, RecursionError) as exc:
        raise HanimError(f"{spec}: cannot read the motion: {exc}") from exc


STAND, BLEND = 1.0, 1.0  # seconds a captured motion starts with: the default pose, then the way into the clip


SMOOTH_HZ = 6.0


def captured_motion(path, offsets=None, bvh: BvhOptions | None = None, *, stand: float = STAND,
                    blend: float = BLEND, smooth_hz: float | None = SMOOTH_HZ):
    """Captured motion (BVH) as the simulator's motion: retargeted onto the 15-joint skeleton of ``offsets``
    (the simulated performer's proportions; default Andy's), slerped between the capture's frames, the
    root's path scaled by leg length and set on the floor the feet stand on, each foot's contact found from
    its height and speed (:func:`hanim_tools.motion.retarget.foot_contacts`).

    A capture starts wherever its take does (mid-stride), and a reset needs the default pose: the motion
    first stands ``stand`` seconds in the default pose where the clip starts, then turns into the clip's
    first pose over ``blend`` seconds (no foot counted as standing then: the feet move), then plays it."""
    from hanim_tools import quat
    from hanim_tools.marg import sim
    from hanim_tools.motion.feet import foot_contacts, lock_feet
    from hanim_tools.motion.retarget import pose_of, retarget, skeleton_target
    from hanim_tools.skeleton import ANDY15_OFFSETS, sole_points

    o = bvh or BvhOptions()
    off = np.array(ANDY15_OFFSETS if offsets is None else offsets, dtype=float)
    tgt = skeleton_target(off)
    clip, report = retarget(read_bvh(str(path)), tgt, mapping=o.mapping, unit=o.unit, reference=o.reference)
    o.report = report
    name = files.display_name(path)
    for line in report.lines():
        log.info("%s: %s", name, line)
    W, P = pose_of(clip, tgt)
    contact, floor = foot_contacts(W, P, tgt, sole_points(off), clip.rate)
    root = lock_feet(W, P, tgt, sole_points(off), contact) - tgt.places[0] - np.array([0.0, floor, 0.0])
    rots, root = _at_the_origin(clip.rotations, root)
    t = clip.times
    if clip.frames < 2:
        t, rots, root, contact = (np.array([0.0, 1.0]), np.repeat(rots, 2, 0), np.repeat(root, 2, 0),
                                  np.repeat(contact, 2, 0))
    lead = stand + blend
    standing = np.array([root[0, 0], 0.0, root[0, 2]])  # the default pose's root, where the clip begins
    J = rots.shape[1]
    rot_spline, root_spline = _splines(t, rots, root, clip.rate, smooth_hz)

    def fn(tq: np.ndarray):
        tq = np.asarray(tq, dtype=float)
        c = np.clip(tq - lead, t[0], t[-1])
        local = quat.normalize(rot_spline(c).reshape(len(tq), J, 4))
        place = root_spline(c)
        w = sim.smoothstep((tq - stand) / blend) if blend > 0 else (tq >= stand).astype(float)
        early = tq < lead
        if early.any():
            local[early] = quat.slerp(np.broadcast_to(quat.identity(), (int(early.sum()), J, 4)), local[early],
                                      np.broadcast_to(w[early, None], (int(early.sum()), J)))
            place[early] = standing + (place[early] - standing) * w[early, None]
        return local, place

    def contacts(tq: np.ndarray) -> np.ndarray:
        tq = np.asarray(tq, dtype=float)
        out = contact[np.clip(np.rint((tq - lead) * clip.rate).astype(int), 0, len(t) - 1)]
        out[tq < lead] = (tq < stand)[tq < lead, None]
        return out

    return sim.Motion(name, float(lead + t[-1] - t[0]), fn, off, contacts)


def _at_the_origin(rotations: np.ndarray, root: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The capture turned and moved to start where every simulated motion does: at the room's origin,
    facing +z (the take's own place and heading in its studio mean nothing to a body reset in the room)."""
    from hanim_tools import quat

    rots = rotations.copy()
    fwd = quat.rotate(rots[0, 0], np.array([0.0, 0.0, 1.0]))
    turn = quat.from_axis_angle(np.array([0.0, 1.0, 0.0]), -float(np.arctan2(fwd[0], fwd[2])))
    rots[:, 0] = quat.multiply(turn, rots[:, 0])
    return rots, quat.rotate(turn, root - np.array([root[0, 0], 0.0, root[0, 2]]))


def _splines(t: np.ndarray, rots: np.ndarray, root: np.ndarray, rate: float, smooth_hz: float | None):
    """Cubic splines through the frames of the joints' quaternions and of the root's place.

    The quaternions' components are made continuous in sign (and normalised where the spline is read):
    the sensors' rates and accelerations are derivatives of the motion, and slerp's corners at each
    captured frame gave the accelerometers spikes of tens of m/s² 30 times a second. Before that, a
    zero-phase low-pass at ``smooth_hz``, as biomechanics filters marker data: the capture's jitter,
    differentiated twice, gave the pelvis "free falls" in a walk.
    """
    from scipy.interpolate import CubicSpline
    from scipy.signal import butter, filtfilt

    from hanim_tools import quat

    flat = quat.continuous(rots).reshape(len(t), -1)
    if smooth_hz and rate > 2.5 * smooth_hz and len(t) > 15:
        b, a = butter(2, smooth_hz / (0.5 * rate))
        flat = filtfilt(b, a, flat, axis=0)
        root = filtfilt(b, a, root, axis=0)
    return CubicSpline(t, flat, axis=0, bc_type="natural"), CubicSpline(t, root, axis=0, bc_type="natural")
