"""Recordings of a live session in MCAP (https://mcap.dev), and reading them back as frames or a clip.

A frame recording (``hanim-record --server``) has three channels (docs/recording.md):

``/hanim/layout``  (JSON, schema ``hanim.Layout``)
    the welcome's skeleton and sensor layout: joint names, parents, rate, estimator; written
    first and again whenever the server's layout changes.
``/hanim/frames``  (message encoding ``hanim-mutup-frame``, schema ``hanim.Frame``)
    each data datagram exactly as the server sent it (docs/protocol.md, "Data datagrams"):
    sequence number, sensor counter, timestamp, and per sensor w, x, y, z and a status byte.
    The log time is when it arrived (ns, Unix), the publish time the frame's own timestamp.
``/hanim/resets``  (JSON, schema ``hanim.Reset``)
    pose calibrations: the frame sequence number they take effect at, who asked, the kind.

Chunks are small (:data:`CHUNK_BYTES`, about a second of 15 sensors at 100 Hz) and compressed
with zstd, so a recording killed mid-way (SIGKILL, a full disk) stays readable up to its last
complete chunk: :func:`read` stops at the damage, says so, and returns what came before.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

import numpy as np
from mcap.writer import CompressionType, Writer

from hanim_tools import jsonin
from hanim_tools import files
from hanim_tools.errors import HanimError, RemoteProtocolError
from hanim_tools.motion.body import PoseSolver
from hanim_tools.motion.clip import Clip
from hanim_tools.mutup import datagrams as D
from hanim_tools.mutup.events import Layout, ResetNotice
from hanim_tools.recording.mcap_safe import Damage, messages
from hanim_tools.recording.table import FrameTable

__all__ = ["FrameRecorder", "SensorRecorder", "Recording", "SensorRecording", "read", "read_sensors", "clip_of",
           "sample_times",
           "CHUNK_BYTES", "PROFILE"]

log = logging.getLogger(__name__)

CHUNK_BYTES = 32 * 1024
PROFILE = "hanim"
LAYOUT_TOPIC, FRAMES_TOPIC, RESETS_TOPIC = "/hanim/layout", "/hanim/frames", "/hanim/resets"
SENSORS_TOPIC, SENSOR_TOPIC = "/hanim/sensors", "/hanim/sensor/"  # raw recordings: the set-up, then per port

_LAYOUT_SCHEMA = {
    "title": "hanim.Layout", "type": "object", "required": ["names", "parents", "rate"],
    "properties": {"names": {"type": "array", "items": {"type": "string"}},
                   "parents": {"type": "array", "items": {"type": "integer"}},
                   "rate": {"type": "number"}, "estimator": {"type": "string"}, "sensors": {"type": "integer"},
                   "calibrated": {"type": "boolean"},
                   "performers": {"type": "array", "items": {"type": "object", "required": ["id", "name"]}},
                   "bodies": {"type": "object", "additionalProperties": {
                       "type": "object", "required": ["height"],
                       "properties": {"height": {"type": "number"}, "lengths": {"type": "object"},
                                      "offsets": {"type": "array", "items": {"type": "array"}}}}}},
}
_RESET_SCHEMA = {
    "title": "hanim.Reset", "type": "object", "required": ["seq", "kind"],
    "properties": {"seq": {"type": "integer"}, "by": {"type": "string"}, "kind": {"type": "string"},
                   "performer": {"type": "string"}},
}
_FRAME_SCHEMA = (b"hanim.Frame: a MUTUP data datagram (docs/protocol.md, Data datagrams), little-endian: magic "
                 b"'MUTD', version u8, performer u8, seq u32, sample counter u32, timestamp u64 (us), joint mask u16. "
                 b"Version 2: flags u8 (1 calibrated, 2 pose, 4 sensors) and 3 reserved bytes; with the pose the root's "
                 b"place x, y, z float32 (metres, X3D world, floor y = 0); then for each joint in the mask a status u8, "
                 b"with the pose its local rotation w, x, y, z float32 (X3D frame), with the sensors its sensor's "
                 b"orientation w, x, y, z float32 (sensor-to-earth, ENU). Version 1: for each sensor in the mask its "
                 b"orientation w, x, y, z float32 and a status u8.")


class FrameRecorder:
    """Writes a frame recording to a binary stream, chunk by chunk."""

    def __init__(self, out: BinaryIO, *, chunk_size: int = CHUNK_BYTES) -> None:
        self.writer = Writer(out, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self.writer.start(profile=PROFILE, library="hanim-tools")
        w = self.writer
        layout_schema = w.register_schema("hanim.Layout", "jsonschema", json.dumps(_LAYOUT_SCHEMA).encode())
        reset_schema = w.register_schema("hanim.Reset", "jsonschema", json.dumps(_RESET_SCHEMA).encode())
        frame_schema = w.register_schema("hanim.Frame", "hanim-mutup-frame", _FRAME_SCHEMA)
        self.layout_channel = w.register_channel(LAYOUT_TOPIC, "json", layout_schema)
        self.frames_channel = w.register_channel(FRAMES_TOPIC, "hanim-mutup-frame", frame_schema)
        self.resets_channel = w.register_channel(RESETS_TOPIC, "json", reset_schema)
        self.frames = 0
        self.layout: Layout | None = None
        self._seq = 0

    def _next(self) -> int:
        self._seq += 1
        return self._seq

    def write_layout(self, layout: Layout, when_ns: int | None = None) -> None:
        t = time.time_ns() if when_ns is None else when_ns
        self.layout = layout
        self.writer.add_message(self.layout_channel, t, json.dumps(layout.to_json()).encode(), t, self._next())

    def write_frame(self, datagram: bytes, timestamp_us: int, when_ns: int | None = None) -> None:
        t = time.time_ns() if when_ns is None else when_ns
        self.writer.add_message(self.frames_channel, t, datagram, int(timestamp_us) * 1000, self._next())
        self.frames += 1

    def write_reset(self, notice: ResetNotice, when_ns: int | None = None) -> None:
        t = time.time_ns() if when_ns is None else when_ns
        body = {"seq": int(notice.seq), "by": notice.by, "kind": notice.kind, "performer": notice.performer}
        self.writer.add_message(self.resets_channel, t, json.dumps(body).encode(), t, self._next())

    def finish(self) -> None:
        self.writer.finish()


class SensorRecorder:
    """Writes a raw sensor recording: every datagram that reached the sensor ports, with its arrival time.

    ``/hanim/sensors`` (JSON) says how the ports were laid out (``layout`` 'sensor' or 'frame',
    ``ports``: how many, ``base_port``, ``rate``); ``/hanim/sensor/<k>`` (message encoding
    ``hanim-marg-datagram``: the bytes as they came, docs/marg.md) holds what port ``base + k`` got.
    """

    def __init__(self, out: BinaryIO, setup: dict, *, chunk_size: int = CHUNK_BYTES) -> None:
        self.writer = Writer(out, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self.writer.start(profile=PROFILE, library="hanim-tools")
        w = self.writer
        setup_schema = w.register_schema("hanim.SensorSetup", "jsonschema", json.dumps({
            "title": "hanim.SensorSetup", "type": "object", "required": ["layout", "ports", "base_port"]}).encode())
        raw_schema = w.register_schema("hanim.SensorDatagram", "hanim-marg-datagram",
                                       b"hanim.SensorDatagram: one UDP datagram as it reached a sensor port "
                                       b"(docs/marg.md); the log time is its arrival (ns, Unix)")
        setup_channel = w.register_channel(SENSORS_TOPIC, "json", setup_schema)
        self.channels = [w.register_channel(f"{SENSOR_TOPIC}{k}", "hanim-marg-datagram", raw_schema)
                         for k in range(int(setup["ports"]))]
        t = time.time_ns()
        w.add_message(setup_channel, t, json.dumps(setup).encode(), t, 0)
        self.datagrams = 0

    def write(self, k: int, data: bytes, when_ns: int | None = None) -> None:
        t = time.time_ns() if when_ns is None else when_ns
        self.datagrams += 1
        self.writer.add_message(self.channels[k], t, data, t, self.datagrams)

    def finish(self) -> None:
        self.writer.finish()


@dataclass
class SensorRecording:
    """A raw sensor recording read back: the set-up and (port offset, arrival ns, bytes) in file order."""

    setup: dict
    datagrams: list[tuple[int, int, bytes]] = field(default_factory=list)
    complete: bool = True


def _messages(path: str | Path):
    """(channel topic, message) of an MCAP file in file order, read with limits
    (:mod:`.mcap_safe`); at damage or a truncated end it says so and yields ``None`` last."""
    with files.open_binary(path, "recording") as f:
        for item in messages(f):
            if isinstance(item, Damage):
                log.warning("%s: the recording is damaged or ends early (%s); read up to there",
                            Path(path).name, item.reason)
                yield None
                return
            yield item.topic, item


def _json(data: bytes, what: str, path):
    try:
        return jsonin.loads(data)
    except (ValueError, RecursionError):
        raise HanimError(f"{path}: its {what} is not JSON (or nests too deep)") from None


def read_sensors(path: str | Path) -> SensorRecording:
    """A raw sensor recording (``hanim-record --sensor-port``)."""
    rec = None
    complete = True
    for item in _messages(path):
        if item is None:
            complete = False
            break
        topic, message = item
        if topic == SENSORS_TOPIC:
            setup = _json(message.data, "sensor set-up", path)
            if not isinstance(setup, dict) or type(setup.get("ports")) is not int \
                    or not 1 <= setup["ports"] <= D.MAX_SENSORS or setup.get("layout", "sensor") not in (
                        "sensor", "frame", "compact"):
                raise HanimError(f"{path}: its sensor set-up is not usable (ports 1 to {D.MAX_SENSORS}, a layout "
                                 "of sensor, frame or compact)")
            rate = setup.get("rate", 100.0)
            if type(rate) not in (int, float) or not 1.0 <= rate <= 10000.0:
                raise HanimError(f"{path}: its sensor set-up's rate {str(rate)[:20]} is not a rate in Hz (1 to 10000)")
            rec = SensorRecording(setup)
        elif topic.startswith(SENSOR_TOPIC) and rec is not None:
            try:
                k = int(topic[len(SENSOR_TOPIC):])
            except ValueError:
                continue
            if 0 <= k < rec.setup["ports"] and 0 <= message.log_time < 1 << 62:
                rec.datagrams.append((k, message.log_time, message.data))
    if rec is None:
        raise HanimError(f"{path}: not a raw sensor recording of hanim-record (no {SENSORS_TOPIC} message)")
    rec.complete = complete
    return rec


def kind_of(path: str | Path) -> str:
    """'frames' or 'sensors': what a recording holds, from its first messages."""
    for item in _messages(path):
        if item is None:
            break
        if item[0] == LAYOUT_TOPIC:
            return "frames"
        if item[0] == SENSORS_TOPIC:
            return "sensors"
    raise HanimError(f"{path}: not a recording of hanim-record (neither {LAYOUT_TOPIC} nor {SENSORS_TOPIC})")


@dataclass
class Recording:
    """A frame recording read back: its layout, frames (in order, a :class:`~.table.FrameTable`:
    column arrays, and a Frame per row), resets."""

    layout: Layout
    frames: FrameTable
    resets: list[ResetNotice] = field(default_factory=list)
    complete: bool = True  # False: the file ends in a damaged or unfinished chunk
    bad_frames: int = 0

    @property
    def received_ns(self) -> np.ndarray:
        return self.frames.received_ns


def read(path: str | Path, *, sensors: bool = True) -> Recording:
    """A frame recording; a damaged or truncated file is read up to the damage (``complete`` False).
    Every message is checked (docs/recording.md): a layout that is not one is an error; a frame or a
    reset that is not one is counted (``bad_frames``) and left out. ``sensors=False`` keeps no sensor
    orientations of frames that carry the pose (what an export needs: less memory)."""
    layout = None
    frames: FrameTable | None = None
    resets: list[ResetNotice] = []
    complete = True
    bad = 0
    raw = False
    for item in _messages(path):
        if item is None:
            complete = False
            log.warning("%s: %d frames before the damage", Path(path).name, len(frames) if frames else 0)
            break
        topic, message = item
        if topic == LAYOUT_TOPIC:
            try:
                new = Layout.from_json(_json(message.data, "layout", path))
            except RemoteProtocolError as exc:
                raise HanimError(f"{path}: its layout is not usable: {exc}") from None
            if frames is not None and new.sensors != layout.sensors:
                raise HanimError(f"{path}: its layout changes the number of joints mid-way ({layout.sensors} "
                                 f"to {new.sensors}); split it where it does")
            layout = new
            if frames is None:
                frames = FrameTable(layout.sensors, sensors=sensors)
        elif topic == FRAMES_TOPIC and frames is not None:
            try:
                if not 0 <= message.log_time < 1 << 62:
                    raise RemoteProtocolError("a log time beyond any clock")
                frames.append(message.data, message.log_time)
            except RemoteProtocolError:
                bad += 1
        elif topic == RESETS_TOPIC:
            notice = _reset(message.data)
            if notice is None:
                bad += 1
            else:
                resets.append(notice)
        elif topic == SENSORS_TOPIC:
            raw = True
            break
    if raw:
        raise HanimError(f"{path}: a raw sensor recording (replay it into a hanim-serve with hanim-replay "
                         "--sensor-port, and record the frames that gives)")
    if layout is None:
        raise HanimError(f"{path}: not a frame recording of hanim-record (no {LAYOUT_TOPIC} message)")
    if bad:
        log.warning("%s: %d frames or resets that are not one were left out", Path(path).name, bad)
    return Recording(layout, frames, resets, complete, bad)


def _reset(data: bytes) -> ResetNotice | None:
    """A recorded reset (an older recording's names no performer: its one performer's); None if it is not one."""
    try:
        msg = jsonin.loads(data)
        return ResetNotice.from_json(msg) if isinstance(msg, dict) else None
    except (ValueError, RecursionError, RemoteProtocolError, TypeError, OverflowError):
        return None


def sample_times(rec: Recording) -> np.ndarray:
    """Each frame's time (s from the first) by the sensors' sample counter (16 bits, wrapping) at the
    layout's rate: the frames' timestamps are when the server received a packet, shared by the
    samples it carried. A jump of more than 10 s (a restarted sender) takes the timestamps'
    difference instead, at least one sample period. A frame repeating its instant gets its time."""
    counters = rec.frames.counter.astype(np.int64)
    stamps = rec.frames.timestamp_us.astype(np.int64)  # below 2^62 (the reader refuses others)
    steps = (np.diff(counters) % 65536) / rec.layout.rate
    jumps = steps > 10.0
    steps[jumps] = np.clip(np.diff(stamps)[jumps] * 1e-6, 1.0 / rec.layout.rate, 3600.0)
    return np.concatenate([[0.0], np.cumsum(steps)])


def clip_of(rec: Recording, performer: str | None = None, *, uncalibrated: bool = False) -> Clip:
    """The body's motion as the clients saw it: each frame's pose (joint rotations and the root's
    place) as the server solved it, times from the sensors' sample counter. Frames before the first
    full reset are left out unless ``uncalibrated`` (a warning says how many). An older recording's
    frames (sensor orientations alone) go through the pose solver, each reset at its frame. With
    several performers in the recording, ``performer`` names one (default: the first)."""
    roster = rec.layout.roster
    name = roster.names[0] if performer is None else performer
    pid = roster.id_of(name)
    if pid is None:
        raise HanimError(f"no performer {name!r} in the recording (it has: {', '.join(roster.names)})")
    if not roster.single:
        rec = Recording(rec.layout, rec.frames.where(rec.frames.performer == pid),
                        [r for r in rec.resets if r.performer == name], rec.complete, rec.bad_frames)
    t = rec.frames
    if not t:
        raise HanimError("the recording holds no frames" + ("" if roster.single else f" of {name}"))
    rest = np.asarray(rec.layout.rest_root(name), dtype=float)
    # Frames that carry the body's pose give it as they are (the columns); an older recording's frames
    # (sensor orientations alone) go through the pose solver, each reset at its frame.
    posed = t.posed
    calibrated = t.calibrated & posed
    rot = None
    if not posed.all():
        rot = np.zeros((len(t), rec.layout.sensors, 4))
        rot[:, :, 0] = 1.0
        rot[posed] = t.local[posed]
        solver = PoseSolver(rec.layout.parents)
        resets = sorted(rec.resets, key=lambda r: r.seq)
        k = 0
        for i in np.flatnonzero(~posed):
            f = t[int(i)]
            while k < len(resets) and resets[k].seq <= f.seq:
                solver.reset(f.quats, f.present, resets[k].kind)
                k += 1
            rot[i] = solver.pose(f.quats, f.present & ((f.status & D.STATUS_NOT_SEEN) == 0))[1]
            calibrated[i] = solver.calibrated
    times = sample_times(rec)
    rows = np.arange(len(t))
    if not uncalibrated:
        if not calibrated.any():
            raise HanimError("the recording holds no calibrated frames: no full reset was taken while it "
                             "recorded (--uncalibrated exports them as they are)")
        if not calibrated.all():
            log.warning("%d frames before the first full reset left out (--uncalibrated keeps them)",
                        int((~calibrated).sum()))
        rows = np.flatnonzero(calibrated)
    # One sample instant sent twice keeps the first of the frames exported: the server sends the
    # instant of a reset again, solved with it, so the calibrated frame is kept when the uncalibrated
    # one before it is left out.
    times = times[rows]
    distinct = np.concatenate([[True], np.diff(times) > 0])
    rows, times = rows[distinct], times[distinct]
    times = times - times[0]
    if rot is None:  # every frame posed: the kept rows straight from the column (one float64 copy)
        rot = t.local.astype(np.float64) if len(rows) == len(t) else t.local[rows].astype(np.float64)
        absent = ~t.present[rows]
        rot[absent] = (1.0, 0.0, 0.0, 0.0)
    else:
        rot = rot[rows]
    negative = rot[..., 0] < 0
    rot[negative] *= -1.0  # the canonical sign, in place
    root = np.where(posed[rows, None], t.root[rows].astype(np.float64), rest) - rest
    return Clip(list(rec.layout.names), list(rec.layout.parents), rec.layout.rate, times, rot, root,
                rest if rec.layout.body_of(name) is not None else None)
