"""MUTUP's UDP datagrams (spec: docs/protocol.md): data frames, address probes and tokens.

Sans-I/O codecs: bytes in, values out, and the reverse; nothing here touches
a socket or the clock. Quaternions are (w, x, y, z), sensor-to-earth, ENU,
as everywhere in hanim-tools.

* a **frame** (server -> client) carries one performer's body at one instant: a 24-byte header
  (its byte 5 names the performer), a flags byte, the root's position, then per joint named in its
  mask a status byte, the joint's local rotation and its sensor's orientation (version 2; version 1,
  which older recordings hold, carried the sensors only);
* a **probe** (client -> server) names the client's session and its probe
  key: "my data link is here";
* a **token** (server -> the probe's source address) carries a fresh random
  token, which the client must return over its TCP link before the server
  streams to that address (return routability). A token is never larger
  than the probe that caused it.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

from hanim_tools.errors import LocalProtocolError, RemoteProtocolError

__all__ = [
    "restamp", "FRAME_VERSION", "FRAME_MAGIC", "PROBE_MAGIC", "TOKEN_MAGIC", "KEY_SIZE", "PROBE_SIZE", "TOKEN_SIZE",
    "STATUS_STALE", "STATUS_SATURATED", "STATUS_NOT_SEEN", "STATUS_INVALID", "STATUS_INFERRED", "STATUS_CONTACT",
    "FLAG_CALIBRATED", "FLAG_POSE", "FLAG_SENSORS", "MAX_SENSORS",
    "Frame", "encode_frame", "decode_frame", "records", "with_status", "FrameReceiver",
    "encode_probe", "decode_probe", "encode_token", "decode_token",
]

FRAME_VERSION = 2
FRAME_MAGIC = b"MUTD"
PROBE_MAGIC = b"MUTP"
TOKEN_MAGIC = b"MUTT"
KEY_SIZE = 16
_ADDR = struct.Struct("<4sI16s")  # magic, session, key or token
PROBE_SIZE = TOKEN_SIZE = _ADDR.size
MAX_SENSORS = 16  # the frame's mask is a u16

# Per-sensor (per-joint) status bits in a frame.
STATUS_STALE = 1  # nothing from the sensor for the stale time (200 ms)
STATUS_SATURATED = 2  # the raw sample hit the end of a converter's range
STATUS_NOT_SEEN = 4  # no sample from this sensor yet (its quaternion is the identity)
STATUS_INVALID = 8  # its last samples were degenerate or its estimate went bad; estimator reset
STATUS_INFERRED = 16  # no sensor on this joint: its rotation follows the body's rules (motion.body)
STATUS_CONTACT = 32  # an ankle joint whose foot stands on the floor

# The frame's flags (byte 24, version 2).
FLAG_CALIBRATED = 1  # the pose is calibrated: a full reset has been taken
FLAG_POSE = 2  # the frame carries the body's pose: the root's position and each joint's local rotation
FLAG_SENSORS = 4  # the frame carries each sensor's own orientation

_HEAD = struct.Struct("<4sBBIIQH")  # magic, version, performer, seq, sample counter, timestamp us, mask
_BODY = struct.Struct("<B3x")  # flags, three reserved bytes
_ROOT = struct.Struct("<3f")
_RECORD_V1 = np.dtype([("q", "<f4", 4), ("s", "u1")])
_RECORDS = {
    FLAG_POSE | FLAG_SENSORS: np.dtype([("s", "u1"), ("l", "<f4", 4), ("q", "<f4", 4)]),
    FLAG_POSE: np.dtype([("s", "u1"), ("l", "<f4", 4)]),
    FLAG_SENSORS: np.dtype([("s", "u1"), ("q", "<f4", 4)]),
    0: np.dtype([("s", "u1")]),
}


@dataclass
class Frame:
    """One data datagram: a performer's pose and its sensors' orientations at one instant.

    ``quats`` are the sensors' orientations (identity where absent or not carried); ``local`` the
    joint-local rotations of the body (X3D frame) and ``root`` the root joint's place (metres, X3D
    world, the floor at y = 0), both None when the frame carries no pose (version 1 frames of older
    recordings, or a server's hub without a body). ``calibrated``: a full reset has been taken.
    """

    seq: int
    counter: int
    timestamp_us: int
    quats: np.ndarray  # (n, 4) w, x, y, z, sensor-to-earth ENU; identity where absent
    status: np.ndarray  # (n,) uint8 status bits
    present: np.ndarray  # (n,) bool: in the datagram's mask
    performer: int = 0  # byte 5: the performer the frame is of (its id in the welcome's roster)
    raw: bytes | None = None  # the datagram it was decoded from (recordings keep it as it came)
    local: np.ndarray | None = None  # (n, 4) joint-local rotations, X3D frame
    root: np.ndarray | None = None  # (3,) metres
    calibrated: bool = False
    version: int = FRAME_VERSION


def _finite(q: np.ndarray) -> None:
    if not np.isfinite(q).all():
        raise LocalProtocolError("a frame may not carry a number that is not finite")


def encode_frame(seq: int, counter: int, timestamp_us: int, quats: np.ndarray | None, status: np.ndarray,
                 mask: int | None = None, performer: int = 0, *, local: np.ndarray | None = None,
                 root=None, calibrated: bool = False) -> bytes:
    """A data datagram (version 2, docs/protocol.md): the 24-byte header, a flags byte (and three
    reserved), the root's position when it carries the pose, then per joint in ``mask`` its status
    byte, its local rotation (with the pose) and its sensor's orientation (with ``quats``).

    Raises :class:`LocalProtocolError` for a number that is not finite: a frame never carries one.
    """
    n = len(status)
    if n > MAX_SENSORS:
        raise LocalProtocolError(f"a frame carries at most {MAX_SENSORS} sensors, got {n}")
    if mask is None:
        mask = (1 << n) - 1
    flags = (FLAG_CALIBRATED if calibrated else 0) | (FLAG_POSE if local is not None else 0) | (
        FLAG_SENSORS if quats is not None else 0)
    head = _HEAD.pack(FRAME_MAGIC, FRAME_VERSION, performer, seq & 0xFFFFFFFF, counter & 0xFFFFFFFF,
                      timestamp_us & 0xFFFFFFFFFFFFFFFF, mask) + _BODY.pack(flags)
    if local is not None:
        r = np.zeros(3) if root is None else np.asarray(root, dtype=float)
        _finite(r)
        head += _ROOT.pack(*r.tolist())
    sel = [k for k in range(n) if mask >> k & 1]
    rec = np.zeros(len(sel), dtype=_RECORDS[flags & (FLAG_POSE | FLAG_SENSORS)])
    rec["s"] = np.asarray(status, dtype=np.uint8)[sel]
    if local is not None:
        lq = np.asarray(local, dtype=np.float32)
        _finite(lq)
        rec["l"] = lq[sel]
    if quats is not None:
        q = np.asarray(quats, dtype=np.float32)
        _finite(q)
        rec["q"] = q[sel]
    return head + rec.tobytes()


def _unit(q: np.ndarray, what: str) -> np.ndarray:
    q = q.astype(np.float64)
    if not np.isfinite(q).all():
        raise RemoteProtocolError(f"frame holds a {what} that is not finite")
    norms = np.linalg.norm(q, axis=1)
    if np.any(np.abs(norms - 1.0) > 1e-3):
        raise RemoteProtocolError(f"frame holds a {what} that is not of unit length")
    return q / norms[:, None]


def decode_frame(data: bytes, n_sensors: int = 15) -> Frame:
    """Parse a data datagram (version 2, or 1 as older recordings hold); raises
    :class:`RemoteProtocolError` for anything malformed."""
    if len(data) < _HEAD.size:
        raise RemoteProtocolError(f"datagram of {len(data)} bytes is shorter than a frame header")
    magic, version, performer, seq, counter, ts, mask = _HEAD.unpack_from(data)
    if magic != FRAME_MAGIC:
        raise RemoteProtocolError("datagram does not start with the MUTD magic")
    if version not in (1, FRAME_VERSION):
        raise RemoteProtocolError(f"frame version {version}, expected {FRAME_VERSION} (or 1)")
    if mask >> n_sensors:
        raise RemoteProtocolError(f"frame names sensors beyond {n_sensors}")
    idx = [k for k in range(n_sensors) if mask >> k & 1]
    at = _HEAD.size
    flags, root = FLAG_SENSORS, None
    if version >= 2:
        if len(data) < at + _BODY.size:
            raise RemoteProtocolError(f"frame of {len(data)} bytes is shorter than its header")
        (flags,) = _BODY.unpack_from(data, at)
        at += _BODY.size
        if flags & ~(FLAG_CALIBRATED | FLAG_POSE | FLAG_SENSORS):
            raise RemoteProtocolError(f"frame flags {flags:#x} name what this client does not know")
        if flags & FLAG_POSE:
            if len(data) < at + _ROOT.size:
                raise RemoteProtocolError(f"frame of {len(data)} bytes is shorter than its header")
            root = np.array(_ROOT.unpack_from(data, at), dtype=np.float64)
            at += _ROOT.size
            if not np.isfinite(root).all() or np.abs(root).max() > 1e6:
                raise RemoteProtocolError("frame's root position is not a place")
        dtype = _RECORDS[flags & (FLAG_POSE | FLAG_SENSORS)]
    else:
        dtype = _RECORD_V1
    expect = at + dtype.itemsize * len(idx)
    if len(data) != expect:
        raise RemoteProtocolError(f"frame of {len(data)} bytes, expected {expect} for {len(idx)} sensors")
    rec = np.frombuffer(data, dtype=dtype, offset=at)
    quats = np.zeros((n_sensors, 4))
    quats[:, 0] = 1.0
    status = np.full(n_sensors, STATUS_NOT_SEEN, dtype=np.uint8)
    present = np.zeros(n_sensors, dtype=bool)
    if flags & FLAG_SENSORS:
        quats[idx] = _unit(rec["q"], "quaternion")
    local = None
    if flags & FLAG_POSE:
        local = np.zeros((n_sensors, 4))
        local[:, 0] = 1.0
        local[idx] = _unit(rec["l"], "joint rotation")
    status[idx] = rec["s"]
    present[idx] = True
    return Frame(seq, counter, ts, quats, status, present, performer, bytes(data), local, root,
                 bool(flags & FLAG_CALIBRATED), version)


def _records_at(data: bytes) -> tuple[int, np.dtype, int]:
    """Where a well-formed frame's per-joint records start, their dtype and their count."""
    version, mask = data[4], _HEAD.unpack_from(data)[6]
    if version < 2:
        return _HEAD.size, _RECORD_V1, bin(mask).count("1")
    (flags,) = _BODY.unpack_from(data, _HEAD.size)
    at = _HEAD.size + _BODY.size + (_ROOT.size if flags & FLAG_POSE else 0)
    return at, _RECORDS[flags & (FLAG_POSE | FLAG_SENSORS)], bin(mask).count("1")


def records(data: bytes) -> np.ndarray:
    """A decoded frame's per-joint records as they were sent (fields ``s``; ``l`` and ``q``, float32, as
    the frame carries them), in mask order: the exact values, for tests and tools that compare bits."""
    at, dtype, n = _records_at(data)
    return np.frombuffer(data, dtype=dtype, count=n, offset=at)


def with_status(data: bytes, bits: int) -> bytes:
    """A data datagram (version 2) with ``bits`` added to every joint's status byte, every other byte
    as it was (an edge marks a silent origin's last frame stale)."""
    if data[4] < 2:
        raise LocalProtocolError("only version 2 frames are restamped with a status")
    at, dtype, n = _records_at(data)
    out = bytearray(data)
    for k in range(n):
        out[at + k * dtype.itemsize] |= bits
    return bytes(out)


def restamp(data: bytes, seq: int, timestamp_us: int | None = None) -> bytes:
    """A data datagram with a new sequence number and (unless None) timestamp, every other byte as it was."""
    out = bytearray(data)
    struct.pack_into("<I", out, 6, seq & 0xFFFFFFFF)
    if timestamp_us is not None:
        struct.pack_into("<Q", out, 14, timestamp_us)
    return bytes(out)


class FrameReceiver:
    """Drops datagrams older than the newest seen, counts gaps, bad datagrams and reorders.

    A sequence number far behind the newest (more than ``restart_gap``) is taken
    as a restarted server, not as an old datagram. ``n_sensors`` comes from the
    server's welcome.
    """

    def __init__(self, n_sensors: int = 15, restart_gap: int = 1000) -> None:
        self.n = n_sensors
        self.restart_gap = restart_gap
        self._newest: dict[int, int] = {}  # per performer (the frame's byte 5): each numbers its own frames
        self.received = 0
        self.gaps = 0  # frames missing between consecutive received ones
        self.old = 0  # dropped: older than the newest
        self.bad = 0  # dropped: malformed

    def forget(self) -> None:
        """Forget every performer's numbering (a restarted server numbers its frames anew)."""
        self._newest.clear()

    def feed(self, data: bytes) -> Frame | None:
        try:
            frame = decode_frame(data, self.n)
        except RemoteProtocolError:
            self.bad += 1
            return None
        return frame if self._fresh(frame.performer, frame.seq) else None

    def note(self, data: bytes) -> tuple[int, int, int] | None:
        """A frame's (performer, seq, timestamp in µs), counted as :meth:`feed` counts it, from its header
        alone: what a recorder needs, which keeps the datagram as it came (its reader validates the rest)."""
        if len(data) < _HEAD.size:
            self.bad += 1
            return None
        magic, version, performer, seq, _, ts, mask = _HEAD.unpack_from(data)
        if magic != FRAME_MAGIC or version not in (1, FRAME_VERSION) or mask >> self.n:
            self.bad += 1
            return None
        return (performer, seq, ts) if self._fresh(performer, seq) else None

    def _fresh(self, performer: int, seq: int) -> bool:
        newest = self._newest.get(performer)
        if newest is not None:
            delta = (seq - newest) & 0xFFFFFFFF
            if delta == 0 or (delta >= 0x80000000 and (0x100000000 - delta) <= self.restart_gap):
                self.old += 1
                return False
            if delta < 0x80000000:
                self.gaps += delta - 1
        self._newest[performer] = seq
        self.received += 1
        return True


def _decode_addressed(data: bytes, magic: bytes) -> tuple[int, bytes] | None:
    if len(data) != _ADDR.size or not data.startswith(magic):
        return None
    _, session, value = _ADDR.unpack(data)
    return session, value


def encode_probe(session: int, key: bytes) -> bytes:
    """The client's probe: its session and probe key (24 bytes, the size of a token)."""
    return _ADDR.pack(PROBE_MAGIC, session & 0xFFFFFFFF, key)


def decode_probe(data: bytes) -> tuple[int, bytes] | None:
    """(session, key) of a probe datagram, or None for anything else."""
    return _decode_addressed(data, PROBE_MAGIC)


def encode_token(session: int, token: bytes) -> bytes:
    """The server's token datagram, sent to a probe's source address."""
    return _ADDR.pack(TOKEN_MAGIC, session & 0xFFFFFFFF, token)


def decode_token(data: bytes) -> tuple[int, bytes] | None:
    """(session, token) of a token datagram, or None for anything else."""
    return _decode_addressed(data, TOKEN_MAGIC)
