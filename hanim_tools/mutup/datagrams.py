"""MUTUP's UDP datagrams (spec: docs/protocol.md): data frames, address probes and tokens.

Sans-I/O codecs: bytes in, values out, and the reverse; nothing here touches
a socket or the clock. Quaternions are (w, x, y, z), sensor-to-earth, ENU,
as everywhere in hanim-tools.

* a **frame** (server -> client) carries the latest orientation and status
  of every sensor of one performer: a 24-byte header (its byte 5 names the
  performer), then (w, x, y, z float32, status u8) per sensor named in its mask;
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
    "STATUS_STALE", "STATUS_SATURATED", "STATUS_NOT_SEEN", "STATUS_INVALID", "MAX_SENSORS",
    "Frame", "encode_frame", "decode_frame", "FrameReceiver",
    "encode_probe", "decode_probe", "encode_token", "decode_token",
]

FRAME_VERSION = 1
FRAME_MAGIC = b"MUTD"
PROBE_MAGIC = b"MUTP"
TOKEN_MAGIC = b"MUTT"
KEY_SIZE = 16
_ADDR = struct.Struct("<4sI16s")  # magic, session, key or token
PROBE_SIZE = TOKEN_SIZE = _ADDR.size
MAX_SENSORS = 16  # the frame's mask is a u16

# Per-sensor status bits in a frame.
STATUS_STALE = 1  # nothing from the sensor for the stale time (200 ms)
STATUS_SATURATED = 2  # the raw sample hit the end of a converter's range
STATUS_NOT_SEEN = 4  # no sample from this sensor yet (its quaternion is the identity)
STATUS_INVALID = 8  # its last samples were degenerate or its estimate went bad; estimator reset

_HEAD = struct.Struct("<4sBBIIQH")  # magic, version, performer, seq, sample counter, timestamp us, mask
_RECORD = np.dtype([("q", "<f4", 4), ("s", "u1")])


@dataclass
class Frame:
    """One data datagram: the latest orientation of every sensor."""

    seq: int
    counter: int
    timestamp_us: int
    quats: np.ndarray  # (n, 4) w, x, y, z, sensor-to-earth ENU; identity where absent
    status: np.ndarray  # (n,) uint8 status bits
    present: np.ndarray  # (n,) bool: in the datagram's mask
    performer: int = 0  # byte 5: the performer the frame is of (its id in the welcome's roster)
    raw: bytes | None = None  # the datagram it was decoded from (recordings keep it as it came)


def encode_frame(seq: int, counter: int, timestamp_us: int, quats: np.ndarray, status: np.ndarray,
                 mask: int | None = None, performer: int = 0) -> bytes:
    """A data datagram: 24-byte header, then (w, x, y, z float32, status u8) per sensor in ``mask``.

    Raises :class:`LocalProtocolError` for a quaternion that is not finite:
    a frame never carries one.
    """
    n = len(quats)
    if n > MAX_SENSORS:
        raise LocalProtocolError(f"a frame carries at most {MAX_SENSORS} sensors, got {n}")
    if mask is None:
        mask = (1 << n) - 1
    q = np.asarray(quats, dtype=np.float32)
    if not np.isfinite(q).all():
        raise LocalProtocolError("a frame may not carry a quaternion that is not finite")
    head = _HEAD.pack(FRAME_MAGIC, FRAME_VERSION, performer, seq & 0xFFFFFFFF, counter & 0xFFFFFFFF,
                      timestamp_us & 0xFFFFFFFFFFFFFFFF, mask)
    sel = [k for k in range(n) if mask >> k & 1]
    rec = np.zeros(len(sel), dtype=_RECORD)
    rec["q"] = q[sel]
    rec["s"] = np.asarray(status, dtype=np.uint8)[sel]
    return head + rec.tobytes()


def decode_frame(data: bytes, n_sensors: int = 15) -> Frame:
    """Parse a data datagram; raises :class:`RemoteProtocolError` for anything malformed."""
    if len(data) < _HEAD.size:
        raise RemoteProtocolError(f"datagram of {len(data)} bytes is shorter than a frame header")
    magic, version, performer, seq, counter, ts, mask = _HEAD.unpack_from(data)
    if magic != FRAME_MAGIC:
        raise RemoteProtocolError("datagram does not start with the MUTD magic")
    if version != FRAME_VERSION:
        raise RemoteProtocolError(f"frame version {version}, expected {FRAME_VERSION}")
    if mask >> n_sensors:
        raise RemoteProtocolError(f"frame names sensors beyond {n_sensors}")
    idx = [k for k in range(n_sensors) if mask >> k & 1]
    expect = _HEAD.size + _RECORD.itemsize * len(idx)
    if len(data) != expect:
        raise RemoteProtocolError(f"frame of {len(data)} bytes, expected {expect} for {len(idx)} sensors")
    rec = np.frombuffer(data, dtype=_RECORD, offset=_HEAD.size)
    q = rec["q"].astype(np.float64)
    if not np.isfinite(q).all():
        raise RemoteProtocolError("frame holds a quaternion that is not finite")
    norms = np.linalg.norm(q, axis=1)
    if np.any(np.abs(norms - 1.0) > 1e-3):
        raise RemoteProtocolError("frame holds a quaternion that is not of unit length")
    quats = np.zeros((n_sensors, 4))
    quats[:, 0] = 1.0
    status = np.full(n_sensors, STATUS_NOT_SEEN, dtype=np.uint8)
    present = np.zeros(n_sensors, dtype=bool)
    quats[idx] = q / norms[:, None]
    status[idx] = rec["s"]
    present[idx] = True
    return Frame(seq, counter, ts, quats, status, present, performer, bytes(data))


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
        newest = self._newest.get(frame.performer)
        if newest is not None:
            delta = (frame.seq - newest) & 0xFFFFFFFF
            if delta == 0 or (delta >= 0x80000000 and (0x100000000 - delta) <= self.restart_gap):
                self.old += 1
                return None
            if delta < 0x80000000:
                self.gaps += delta - 1
        self._newest[frame.performer] = frame.seq
        self.received += 1
        return frame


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
