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
from struct import error as struct_error
from typing import BinaryIO

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader
from mcap.writer import CompressionType, Writer

from hanim_tools import files, quat
from hanim_tools.errors import HanimError, RemoteProtocolError
from hanim_tools.motion.body import PoseSolver
from hanim_tools.motion.clip import Clip
from hanim_tools.mutup import datagrams as D
from hanim_tools.mutup.events import Layout, ResetNotice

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
    """(channel topic, message) of an MCAP file in file order; stops quietly at a truncated end and
    yields ``None`` last if it did."""
    with files.open_binary(path, "recording") as f:
        try:
            # In file order, not sorted by time: sorting would read the whole file before the first
            # message, and a killed recording has no end to read.
            for _, channel, message in NonSeekingReader(f, validate_crcs=True).iter_messages(log_time_order=False):
                yield channel.topic, message
        except (McapError, EOFError, ValueError, OSError, struct_error) as exc:
            log.warning("%s: the recording ends early (%s); read up to its last complete chunk",
                        Path(path).name, type(exc).__name__)
            yield None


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
            try:
                setup = json.loads(message.data)
                ports = int(setup["ports"])
                if not 1 <= ports <= D.MAX_SENSORS:
                    raise ValueError(ports)
            except (ValueError, KeyError, TypeError):
                raise HanimError(f"{path}: its sensor set-up is not usable") from None
            rec = SensorRecording(setup)
        elif topic.startswith(SENSOR_TOPIC) and rec is not None:
            try:
                k = int(topic[len(SENSOR_TOPIC):])
            except ValueError:
                continue
            if 0 <= k < int(rec.setup["ports"]):
                rec.datagrams.append((k, message.log_time, bytes(message.data)))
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
    """A frame recording read back: its layout, frames (in order) with their receive times, resets."""

    layout: Layout
    frames: list[D.Frame] = field(default_factory=list)
    received_ns: list[int] = field(default_factory=list)
    resets: list[ResetNotice] = field(default_factory=list)
    complete: bool = True  # False: the file ends in a damaged or unfinished chunk
    bad_frames: int = 0


def read(path: str | Path) -> Recording:
    """A frame recording; a truncated file is read up to its last complete chunk (``complete`` False)."""
    layout = None
    frames: list[D.Frame] = []
    received: list[int] = []
    resets: list[ResetNotice] = []
    complete = True
    bad = 0
    raw = False
    for item in _messages(path):
        if item is None:
            complete = False
            log.warning("%s: %d frames before the damage", Path(path).name, len(frames))
            break
        topic, message = item
        if topic == LAYOUT_TOPIC:
            try:
                layout = Layout.from_json(json.loads(message.data))
            except (ValueError, RemoteProtocolError) as exc:
                raise HanimError(f"{path}: its layout is not usable: {exc}") from None
        elif topic == FRAMES_TOPIC and layout is not None:
            try:
                frames.append(D.decode_frame(message.data, layout.sensors))
                received.append(message.log_time)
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
    return Recording(layout, frames, received, resets, complete, bad)


def _reset(data: bytes) -> ResetNotice | None:
    """A recorded reset (an older recording's names no performer: its one performer's)."""
    try:
        msg = json.loads(data)
    except (ValueError, RecursionError):
        return None
    return ResetNotice.from_json(msg) if isinstance(msg, dict) else None


def sample_times(rec: Recording) -> np.ndarray:
    """Each frame's time (s from the first) by the sensors' sample counter (16 bits, wrapping) at the
    layout's rate: the frames' timestamps are when the server received a packet, shared by the
    samples it carried. A jump of more than 10 s (a restarted sender) takes the timestamps'
    difference instead, at least one sample period. A frame repeating its instant gets its time."""
    counters = np.array([f.counter for f in rec.frames], dtype=np.int64)
    stamps = np.array([f.timestamp_us for f in rec.frames], dtype=np.int64)
    steps = (np.diff(counters) % 65536) / rec.layout.rate
    jumps = steps > 10.0
    steps[jumps] = np.maximum(np.diff(stamps)[jumps] * 1e-6, 1.0 / rec.layout.rate)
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
        rec = Recording(rec.layout, [f for f in rec.frames if f.performer == pid],
                        [t for f, t in zip(rec.frames, rec.received_ns) if f.performer == pid],
                        [r for r in rec.resets if r.performer == name], rec.complete, rec.bad_frames)
    if not rec.frames:
        raise HanimError("the recording holds no frames" + ("" if roster.single else f" of {name}"))
    n = len(rec.frames)
    rot = np.empty((n, rec.layout.sensors, 4))
    root = np.zeros((n, 3))
    calibrated = np.zeros(n, dtype=bool)
    rest = np.asarray(rec.layout.rest_root(name), dtype=float)
    solver = PoseSolver(rec.layout.parents)
    resets = sorted(rec.resets, key=lambda r: r.seq)
    k = 0
    for i, f in enumerate(rec.frames):
        if f.local is not None:
            rot[i], root[i], calibrated[i] = f.local, f.root, f.calibrated
            continue
        while k < len(resets) and resets[k].seq <= f.seq:
            solver.reset(f.quats, f.present, resets[k].kind)
            k += 1
        rot[i] = solver.pose(f.quats, f.present & ((f.status & D.STATUS_NOT_SEEN) == 0))[1]
        root[i] = rest
        calibrated[i] = solver.calibrated
    times = sample_times(rec)
    keep = np.concatenate([[True], np.diff(times) > 0])  # one sample instant sent twice keeps the first
    if not uncalibrated:
        if not calibrated.any():
            raise HanimError("the recording holds no calibrated frames: no full reset was taken while it "
                             "recorded (--uncalibrated exports them as they are)")
        if not calibrated.all():
            log.warning("%d frames before the first full reset left out (--uncalibrated keeps them)",
                        int((~calibrated & keep).sum()))
        keep &= calibrated
    times = times[keep] - times[keep][0]
    return Clip(list(rec.layout.names), list(rec.layout.parents), rec.layout.rate, times,
                quat.canonical(rot[keep]), root[keep] - rest, rest if rec.layout.body_of(name) is not None else None)
