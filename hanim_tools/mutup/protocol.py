"""MUTUP: a TCP control link plus a UDP data link per client (spec: docs/protocol.md).

Sans-I/O: nothing here touches a socket, an event loop or the clock. The
classes take bytes (and the current time, from the caller) and return
events and bytes to send; the asyncio server and client are thin layers
around them, and the tests drive them directly.

Control messages are JSON objects, each preceded by its length as a
big-endian u16, at most :data:`MAX_CONTROL` bytes. Data datagrams are
binary (:func:`encode_frame`). Quaternions are (w, x, y, z), sensor-to-earth,
ENU, as everywhere in hanim-tools.
"""

from __future__ import annotations

import enum
import hashlib
import hmac
import json
import secrets
import struct
from dataclasses import dataclass, field

import numpy as np

from ..errors import ProtocolError

__all__ = [
    "VERSION", "MAX_CONTROL", "STATUS_STALE", "STATUS_SATURATED", "STATUS_NOT_SEEN",
    "encode_control", "ControlDecoder", "encode_frame", "decode_frame", "Frame", "FrameReceiver",
    "encode_cookie", "decode_cookie", "auth_digest", "State", "ServerConnection", "ClientConnection",
    "Event", "FRAME_MAGIC", "COOKIE_MAGIC",
]

VERSION = 1
MAX_CONTROL = 4096
FRAME_MAGIC = b"MUTD"
COOKIE_MAGIC = b"MUTC"
COOKIE_SIZE = 16
# Per-sensor status bits in a frame.
STATUS_STALE = 1  # nothing from the sensor for 200 ms
STATUS_SATURATED = 2  # the raw sample hit the end of a converter's range
STATUS_NOT_SEEN = 4  # no sample from this sensor yet (its quaternion is the identity)

_HEAD = struct.Struct("<4sBBIIQH")  # magic, version, flags, seq, sample counter, timestamp us, mask
_SENSOR = struct.Struct("<4fB")


# --------------------------------------------------------------------------
# Control framing


def encode_control(msg: dict) -> bytes:
    """One control message on the wire: u16 length, then compact JSON."""
    body = json.dumps(msg, separators=(",", ":"), sort_keys=True).encode("utf-8")
    if len(body) > MAX_CONTROL:
        raise ProtocolError(f"control message of {len(body)} bytes exceeds the {MAX_CONTROL}-byte limit")
    return struct.pack(">H", len(body)) + body


class ControlDecoder:
    """Split a TCP byte stream into control messages; raise ProtocolError on any violation."""

    def __init__(self, limit: int = MAX_CONTROL) -> None:
        self._buf = bytearray()
        self.limit = limit

    def feed(self, data: bytes) -> list[dict]:
        self._buf += data
        out = []
        while len(self._buf) >= 2:
            (n,) = struct.unpack_from(">H", self._buf)
            if n > self.limit:
                raise ProtocolError(f"control message of {n} bytes exceeds the {self.limit}-byte limit")
            if len(self._buf) < 2 + n:
                break
            body = bytes(self._buf[2:2 + n])
            del self._buf[:2 + n]
            try:
                msg = json.loads(body.decode("utf-8"))
            except (UnicodeDecodeError, ValueError) as exc:
                raise ProtocolError(f"control message is not JSON: {exc}") from exc
            if not isinstance(msg, dict) or not isinstance(msg.get("type"), str):
                raise ProtocolError("control message must be an object with a 'type'")
            out.append(msg)
        return out


# --------------------------------------------------------------------------
# Data datagrams


@dataclass
class Frame:
    """One data datagram: the latest orientation of every sensor."""

    seq: int
    counter: int
    timestamp_us: int
    quats: np.ndarray  # (n, 4) w, x, y, z, sensor-to-earth ENU; identity where absent
    status: np.ndarray  # (n,) uint8 status bits
    present: np.ndarray  # (n,) bool: in the datagram's mask
    flags: int = 0


def encode_frame(seq: int, counter: int, timestamp_us: int, quats: np.ndarray, status: np.ndarray,
                 mask: int | None = None, flags: int = 0) -> bytes:
    """A data datagram: 24-byte header, then (w, x, y, z float32, status u8) per sensor in ``mask``."""
    n = len(quats)
    if mask is None:
        mask = (1 << n) - 1
    head = _HEAD.pack(FRAME_MAGIC, VERSION, flags, seq & 0xFFFFFFFF, counter & 0xFFFFFFFF,
                      timestamp_us & 0xFFFFFFFFFFFFFFFF, mask)
    rec = np.zeros(bin(mask).count("1"), dtype=[("q", "<f4", 4), ("s", "u1")])
    sel = [k for k in range(n) if mask >> k & 1]
    rec["q"] = np.asarray(quats, dtype=np.float32)[sel]
    rec["s"] = np.asarray(status, dtype=np.uint8)[sel]
    return head + rec.tobytes()


def decode_frame(data: bytes, n_sensors: int = 15) -> Frame:
    """Parse a data datagram; raises ProtocolError for anything malformed."""
    if len(data) < _HEAD.size:
        raise ProtocolError(f"datagram of {len(data)} bytes is shorter than a frame header")
    magic, version, flags, seq, counter, ts, mask = _HEAD.unpack_from(data)
    if magic != FRAME_MAGIC:
        raise ProtocolError("datagram does not start with the MUTD magic")
    if version != VERSION:
        raise ProtocolError(f"frame version {version}, expected {VERSION}")
    if mask >> n_sensors:
        raise ProtocolError(f"frame names sensors beyond {n_sensors}")
    idx = [k for k in range(n_sensors) if mask >> k & 1]
    expect = _HEAD.size + _SENSOR.size * len(idx)
    if len(data) != expect:
        raise ProtocolError(f"frame of {len(data)} bytes, expected {expect} for {len(idx)} sensors")
    rec = np.frombuffer(data, dtype=[("q", "<f4", 4), ("s", "u1")], offset=_HEAD.size)
    quats = np.zeros((n_sensors, 4))
    quats[:, 0] = 1.0
    status = np.full(n_sensors, STATUS_NOT_SEEN, dtype=np.uint8)
    present = np.zeros(n_sensors, dtype=bool)
    q = rec["q"].astype(np.float64)
    if not np.isfinite(q).all():
        raise ProtocolError("frame holds a quaternion that is not finite")
    norms = np.linalg.norm(q, axis=1)
    if np.any(np.abs(norms - 1.0) > 1e-3):
        raise ProtocolError("frame holds a quaternion that is not of unit length")
    quats[idx] = q / norms[:, None]
    status[idx] = rec["s"]
    present[idx] = True
    return Frame(seq, counter, ts, quats, status, present, flags)


class FrameReceiver:
    """Drops datagrams older than the newest seen, counts gaps, bad datagrams and reorders.

    A sequence number far behind the newest (more than ``restart_gap``) is taken
    as a restarted server, not as an old datagram.
    """

    def __init__(self, n_sensors: int = 15, restart_gap: int = 1000) -> None:
        self.n = n_sensors
        self.restart_gap = restart_gap
        self.newest: int | None = None
        self.received = 0
        self.gaps = 0  # frames missing between consecutive received ones
        self.old = 0  # dropped: older than the newest
        self.bad = 0  # dropped: malformed

    def feed(self, data: bytes) -> Frame | None:
        try:
            frame = decode_frame(data, self.n)
        except ProtocolError:
            self.bad += 1
            return None
        if self.newest is not None:
            delta = (frame.seq - self.newest) & 0xFFFFFFFF
            if delta == 0 or (delta >= 0x80000000 and (0x100000000 - delta) <= self.restart_gap):
                self.old += 1
                return None
            if delta < 0x80000000:
                self.gaps += delta - 1
        self.newest = frame.seq
        self.received += 1
        return frame


def encode_cookie(cookie: bytes) -> bytes:
    return COOKIE_MAGIC + cookie


def decode_cookie(data: bytes) -> bytes | None:
    """The cookie of a proof datagram, or None for anything else."""
    if len(data) == len(COOKIE_MAGIC) + COOKIE_SIZE and data.startswith(COOKIE_MAGIC):
        return bytes(data[len(COOKIE_MAGIC):])
    return None


def auth_digest(secret: bytes, nonce: str, name: str) -> str:
    """HMAC-SHA256 over the server's nonce and the client's name: the secret never crosses the wire."""
    return hmac.new(secret, f"{nonce}|{name}".encode(), hashlib.sha256).hexdigest()


# --------------------------------------------------------------------------
# Connection state machines


class State(enum.Enum):
    CHALLENGED = "challenged"  # server sent its challenge, awaits hello
    HELLO_SENT = "hello_sent"  # client sent hello, awaits welcome
    WELCOMED = "welcomed"  # session set up; the client must prove its UDP address
    STREAMING = "streaming"  # frames flow
    CLOSED = "closed"


_SERVER_TRANSITIONS = {
    (State.CHALLENGED, "hello"): State.WELCOMED,
    (State.WELCOMED, "proved"): State.STREAMING,
}
_CLIENT_TRANSITIONS = {
    (State.CHALLENGED, "hello"): State.HELLO_SENT,
    (State.HELLO_SENT, "welcome"): State.WELCOMED,
    (State.WELCOMED, "ready"): State.STREAMING,
}


@dataclass
class Event:
    """Something the connection's owner must act on: ``kind`` and its data."""

    kind: str  # server: hello, status, reset, bye, pong, closed; client: welcome, ready, ...
    data: dict = field(default_factory=dict)


class _Connection:
    _table: dict = {}

    def __init__(self) -> None:
        self.state = State.CHALLENGED
        self._out = bytearray()
        self._decoder = ControlDecoder()

    def _go(self, trigger: str) -> None:
        nxt = self._table.get((self.state, trigger))
        if nxt is None:
            raise ProtocolError(f"{trigger!r} is not allowed in state {self.state.value}")
        self.state = nxt

    def send(self, msg: dict) -> None:
        self._out += encode_control(msg)

    def data_to_send(self) -> bytes:
        out = bytes(self._out)
        self._out.clear()
        return out

    def close(self) -> None:
        self.state = State.CLOSED


class ServerConnection(_Connection):
    """The server's side of one client's control link.

    Created when the TCP connection is accepted; it queues the challenge at
    once. :meth:`receive` takes bytes and returns events; a protocol
    violation raises :class:`ProtocolError` (the owner sends an error and
    closes) and leaves the state as it was.
    """

    _table = _SERVER_TRANSITIONS

    def __init__(self, *, secret: bytes | None, now: float, nonce: str | None = None) -> None:
        super().__init__()
        self.secret = secret
        self.nonce = nonce or secrets.token_hex(16)
        self.cookie = secrets.token_bytes(COOKIE_SIZE)
        self.created = now
        self.last_heard = now
        self.name = ""
        self.send({"type": "challenge", "version": VERSION, "nonce": self.nonce, "auth": secret is not None})

    def receive(self, data: bytes, now: float) -> list[Event]:
        if self.state is State.CLOSED:
            return []
        events = []
        for msg in self._decoder.feed(data):
            self.last_heard = now
            events.append(self._handle(msg))
        return events

    def _handle(self, msg: dict) -> Event:
        kind = msg["type"]
        if kind == "hello":
            if self.state is not State.CHALLENGED:
                raise ProtocolError("hello after the handshake")
            if msg.get("version") != VERSION:
                raise ProtocolError(f"protocol version {msg.get('version')!r} is not supported (server speaks {VERSION})")
            name = msg.get("name", "")
            if not isinstance(name, str) or len(name) > 64:
                raise ProtocolError("client name must be a string of at most 64 characters")
            if self.secret is not None:
                auth = msg.get("auth")
                if not isinstance(auth, str) or not hmac.compare_digest(auth, auth_digest(self.secret, self.nonce, name)):
                    raise ProtocolError("authentication failed")
            self._go("hello")
            self.name = name
            return Event("hello", {"name": name})
        if self.state is State.CHALLENGED:
            raise ProtocolError(f"{kind!r} before hello")
        if kind in ("status", "reset", "bye", "pong"):
            return Event(kind, msg)
        raise ProtocolError(f"unknown control message {kind!r}")

    def welcome(self, session: int, udp_port: int, layout: dict) -> None:
        self.send({"type": "welcome", "session": session, "cookie": self.cookie.hex(), "udp_port": udp_port,
                   **layout})

    def proved(self) -> None:
        """The client's cookie came back over UDP: start streaming."""
        self._go("proved")
        self.send({"type": "ready"})


class ClientConnection(_Connection):
    """The client's side of the control link; it waits for the server's challenge."""

    _table = _CLIENT_TRANSITIONS

    def __init__(self, *, name: str, secret: bytes | None = None) -> None:
        super().__init__()
        self.name = name
        self.secret = secret
        self.cookie: bytes | None = None
        self.welcome: dict = {}
        self._challenged = False

    def receive(self, data: bytes) -> list[Event]:
        events = []
        for msg in self._decoder.feed(data):
            kind = msg["type"]
            if kind == "challenge" and not self._challenged:
                self._challenged = True
                if msg.get("version") != VERSION:
                    raise ProtocolError(f"server speaks protocol {msg.get('version')!r}, this client {VERSION}")
                if msg.get("auth") and self.secret is None:
                    raise ProtocolError("the server requires a shared secret (--secret)")
                hello = {"type": "hello", "version": VERSION, "name": self.name}
                if self.secret is not None:
                    hello["auth"] = auth_digest(self.secret, str(msg.get("nonce", "")), self.name)
                self._go("hello")
                self.send(hello)
            elif kind == "welcome":
                self._go("welcome")
                try:
                    self.cookie = bytes.fromhex(msg["cookie"])
                except (KeyError, TypeError, ValueError) as exc:
                    raise ProtocolError("welcome without a valid cookie") from exc
                self.welcome = msg
                events.append(Event("welcome", msg))
            elif kind == "ready":
                self._go("ready")
                events.append(Event("ready", msg))
            elif kind == "ping":
                self.send({"type": "pong", "t": msg.get("t")})
            elif kind in ("busy", "error", "bye", "status", "reset"):
                events.append(Event(kind, msg))
            else:
                raise ProtocolError(f"unknown control message {kind!r}")
        return events
