"""SlimeVR trackers in: the trackers' UDP protocol (port 6969), sans-I/O.

SlimeVR trackers (ESP boards with an IMU, owoTrack phones) fuse their own orientation and send
it to a server over UDP. What is here follows the protocol as SlimeVR's open firmware sends it
and its server reads it (SlimeVR-Tracker-ESP ``src/network``, SlimeVR-Server ``tracking/trackers/udp``):

* every tracker packet starts with its type (u32 big-endian) and a packet number (u64 BE,
  increasing; the server drops one that is not newer), then its payload, all big-endian;
* **handshake** (3): board, IMU and MCU types, three unused ints, firmware build (u32 each), the
  firmware version (u8 length + ASCII), the MAC address (6 bytes), then optional fields. The
  server answers with the byte 3 and ``Hey OVR =D 5`` (no type word, no number);
* **sensor info** (15): sensor id, status (0 offline, 1 ok, 2 error), IMU type, ...; the server
  acknowledges with the type word, the sensor id and the status (no number), or the tracker
  sends it again every second;
* **rotation data** (17): sensor id, data type (1 normal), x, y, z, w (f32), accuracy (u8);
  the legacy **rotation** (1) is x, y, z, w for sensor 0;
* **acceleration** (4): x, y, z (f32), sensor id; **battery** (12): voltage, level (0..1);
  **signal strength** (19), **temperature** (20), **tap** (13), **error** (14);
  **user action** (21): 2 full reset, 3 yaw reset, 4 mounting reset (a button on the tracker);
* **feature flags** (22): the tracker's flags; the server answers with its own (here: none, so
  the tracker sends no bundles); **bundle** (100): u16 length + (type u32, payload) each;
* **heartbeat**: the server sends type 1 (with a number) every 0.5 s, the tracker answers with
  type 0; a tracker that hears nothing for 3 s goes back to looking for a server.

The quaternion maps the tracker's sensor frame into its own earth frame with Z up (SlimeVR's
server turns it by -90° about X into Y-up). That is this project's sensor-to-earth, ENU frame
up to a turn about the vertical, which a tracker without a magnetometer cannot know; the pose
solver's full and mounting resets take it out (docs/interop.md). Quaternions here are
(w, x, y, z), Hamilton.
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass


from hanim_tools import jsonin
from hanim_tools.errors import HanimError

__all__ = [
    "PORT", "HANDSHAKE_REPLY", "Handshake", "Rotation", "Accel", "Battery", "SensorInfo", "Ping", "Heartbeat",
    "FeatureFlags", "UserAction", "parse", "TrackerId", "load_assignments", "dump_assignments",
    "USER_RESETS", "parse_tracker_id", "tracker_key",
]

PORT = 6969
HANDSHAKE_REPLY = b"\x03Hey OVR =D 5"
USER_RESETS = {2: "full", 3: "yaw", 4: "mounting"}
MAX_SENSORS_PER_DEVICE = 32

_HEAD = struct.Struct(">IQ")
_F = struct.Struct(">f")


@dataclass(frozen=True)
class Handshake:
    board: int
    imu: int
    mcu: int
    protocol: int
    firmware: str
    mac: str | None


@dataclass(frozen=True)
class Rotation:
    sensor: int
    quat: tuple[float, float, float, float]  # w, x, y, z
    data_type: int = 1


@dataclass(frozen=True)
class Accel:
    sensor: int
    vector: tuple[float, float, float]


@dataclass(frozen=True)
class Battery:
    voltage: float
    level: float  # 0..1


@dataclass(frozen=True)
class SensorInfo:
    sensor: int
    status: int
    imu: int = 0


@dataclass(frozen=True)
class Ping:
    ping_id: int


@dataclass(frozen=True)
class Heartbeat:
    pass


@dataclass(frozen=True)
class FeatureFlags:
    flags: bytes


@dataclass(frozen=True)
class UserAction:
    action: int


class _Reader:
    def __init__(self, data: bytes, at: int = 0) -> None:
        self.data, self.at = data, at

    def left(self) -> int:
        return len(self.data) - self.at

    def take(self, fmt: str):
        s = struct.calcsize(fmt)
        if self.left() < s:
            raise ValueError("packet too short")
        v = struct.unpack_from(">" + fmt, self.data, self.at)
        self.at += s
        return v

    def short_string(self) -> str:
        (n,) = self.take("B")
        if self.left() < n:
            raise ValueError("string runs past the packet")
        s = self.data[self.at:self.at + n]
        self.at += n
        return s.split(b"\0", 1)[0].decode("ascii", "replace")


def _quat(x: float, y: float, z: float, w: float) -> tuple[float, float, float, float] | None:
    """(w, x, y, z) of unit length, or None for a quaternion that is not finite or is zero."""
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if not math.isfinite(n) or n < 1e-6:
        return None
    return (w / n, x / n, y / n, z / n)


def _payload(ptype: int, r: _Reader) -> list:
    if ptype == 0:
        return [Heartbeat()]
    if ptype == 3:
        board, imu, mcu = r.take("iii")
        protocol, firmware, mac = 0, "", None
        if r.left() >= 12:
            r.take("iii")
        if r.left() >= 4:
            (protocol,) = r.take("i")
        if r.left() >= 1:
            firmware = r.short_string()
        if r.left() >= 6:
            raw = r.data[r.at:r.at + 6]
            r.at += 6
            mac = ":".join(f"{b:02X}" for b in raw)
            if mac == "00:00:00:00:00:00":
                mac = None
        return [Handshake(board, imu, mcu, protocol, firmware, mac)]
    if ptype == 17:
        sensor, dtype = r.take("BB")
        q = _quat(*r.take("ffff"))
        return [] if q is None else [Rotation(sensor, q, dtype)]
    if ptype == 1:
        q = _quat(*r.take("ffff"))
        return [] if q is None else [Rotation(0, q)]
    if ptype == 4:
        v = r.take("fff")
        sensor = r.take("B")[0] if r.left() else 0
        return [Accel(sensor, v)]
    if ptype == 12:
        (a,) = r.take("f")
        if r.left() >= 4:
            (b,) = r.take("f")
            return [Battery(a, b)]
        return [Battery(0.0, a)]
    if ptype == 15:
        sensor, status = r.take("BB")
        imu = r.take("B")[0] if r.left() else 0
        return [SensorInfo(sensor, status, imu)]
    if ptype == 10:
        return [Ping(r.take("i")[0])]
    if ptype == 22:
        return [FeatureFlags(bytes(r.data[r.at:]))]
    if ptype == 21:
        return [UserAction(r.take("B")[0])]
    return []  # signal strength, temperature, tap, error, serial, flex...: not used here


def parse(data: bytes) -> tuple[int, list]:
    """A tracker datagram: (its packet number, its packets). Raises ValueError when malformed.

    A handshake's packet number is 0. Unknown packet types give no packets.
    """
    if len(data) < _HEAD.size:
        raise ValueError(f"datagram of {len(data)} bytes is shorter than a packet header")
    ptype, number = _HEAD.unpack_from(data)
    if ptype in (100, 101):
        out: list = []
        r = _Reader(data, _HEAD.size)
        for _ in range(256):
            if not r.left():
                break
            (n,) = r.take("H" if ptype == 100 else "B")
            if n == 0 or n > r.left():
                raise ValueError("bundle part runs past the datagram")
            part = _Reader(data[r.at:r.at + n])
            r.at += n
            (inner,) = part.take("I" if ptype == 100 else "B")
            out += _payload(inner, part)
        return number, out
    return number, _payload(ptype, _Reader(data, _HEAD.size))


def heartbeat() -> bytes:
    return _HEAD.pack(1, 0)


def sensor_info_ack(sensor: int, status: int) -> bytes:
    return struct.pack(">IBB", 15, sensor & 0xFF, status & 0xFF)


def feature_flags_reply() -> bytes:
    return _HEAD.pack(22, 0) + b"\0"  # no server features: the tracker sends each packet on its own


# -- the trackers' state -------------------------------------------------------------------------------

TrackerId = tuple[str, int]  # (MAC, or the address when a tracker has none; sensor id)


def tracker_key(t: TrackerId) -> str:
    return f"{t[0]}/{t[1]}"


def parse_tracker_id(text: str) -> TrackerId:
    ident, sep, sensor = str(text).rpartition("/")
    if not sep or not ident or not sensor.isdigit() or len(ident) > 64:
        raise HanimError(f"tracker {text!r} is not MAC/sensor (e.g. 'AA:BB:CC:DD:EE:FF/0')")
    return ident.upper(), int(sensor)


def load_assignments(text: str, source: str = "trackers file") -> dict[TrackerId, str]:
    """A tracker file: ``{"trackers": [{"tracker": "AA:BB:CC:DD:EE:FF/0", "joint": "l_elbow"}, ...]}``."""
    try:
        doc = jsonin.loads(text)
        rows = doc["trackers"]
        if not isinstance(rows, list):
            raise TypeError
        return {parse_tracker_id(r["tracker"]): str(r["joint"]) for r in rows}
    except (ValueError, KeyError, TypeError) as exc:
        raise HanimError(f"{source}: expected {{\"trackers\": [{{\"tracker\": \"MAC/sensor\", \"joint\": "
                         f"NAME}}, ...]}} ({exc.__class__.__name__}: {exc})") from None


def dump_assignments(assignments: dict[TrackerId, str]) -> str:
    rows = [{"tracker": tracker_key(t), "joint": j} for t, j in sorted(assignments.items())]
    return json.dumps({"trackers": rows}, indent=2) + "\n"
