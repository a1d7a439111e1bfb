"""The SlimeVR trackers a server knows, sans-I/O: datagrams and the time in; replies and orientations out.

The trackers' protocol (:mod:`.slimevr`) has no authentication, and trackers share a Wi-Fi with
whoever else is on it, so the table of boards is guarded (docs/security.md):

* **it cannot be filled for good**: boards that stopped answering are forgotten (unassigned ones
  after ``forget_after`` seconds of silence); when the table is full, a board that is lost (silent
  for ``timeout``) and carries no assigned tracker makes room, and a handshake from a MAC the
  assignments name takes the place of an unassigned board even if that one is live; one address
  holds at most ``per_address`` boards and may handshake ``handshake_rate`` times a second
  (a burst of twice that);
* **heartbeats are no amplifier**: a board gets one only if it sent something since the last one;
* **a packet number cannot freeze a tracker**: a number more than :data:`NUMBER_JUMP` ahead of the
  last is taken only when the next packet goes on from it, and a tracker whose numbers start again
  lower (a restart, a rollover, or a forged number far ahead) is followed again after
  :data:`RESYNC` packets in a row;
* **a MAC cannot be taken over silently**: a handshake with a known MAC from another address is
  logged with both addresses and shown on the tracker's panel row; with ``pin``, it is refused
  until the board's first address has been silent for ``timeout``.
"""

from __future__ import annotations

import logging
import math
import struct
from dataclasses import dataclass, field

import numpy as np

from hanim_tools.adapters.slimevr import (
    HANDSHAKE_REPLY,
    MAX_SENSORS_PER_DEVICE,
    USER_RESETS,
    Battery,
    FeatureFlags,
    Handshake,
    Ping,
    Rotation,
    SensorInfo,
    TrackerId,
    UserAction,
    feature_flags_reply,
    heartbeat,
    parse,
    sensor_info_ack,
    tracker_key,
)
from hanim_tools.errors import HanimError
from hanim_tools.mutup.limits import TokenBucket

__all__ = ["TrackerSet", "TrackerStats", "MAX_DEVICES", "NUMBER_JUMP", "RESYNC"]

log = logging.getLogger(__name__)

MAX_DEVICES = 64
NUMBER_JUMP = 1000  # packets a number may move ahead at once (10 s of a tracker at 100 Hz)
RESYNC = 20  # packets in a row, numbered below the last, after which their numbering is followed
IDLE_AFTER = 1.0  # seconds a board that never streamed may stay silent before it may make room for another


@dataclass
class _Sensor:
    status: int = 1
    quat: tuple | None = None
    last: float = -math.inf
    rotations: int = 0


@dataclass
class _Device:
    ident: str
    addr: tuple
    firmware: str
    board: int
    last_heard: float
    number: int = 0
    battery: float | None = None
    sensors: dict[int, _Sensor] = field(default_factory=dict)
    heard: bool = True  # sent something since the last heartbeat
    ahead: int | None = None  # a number far ahead, waiting for the next to go on from it
    behind: int = 0  # the last of the packets numbered below ``number`` in a row
    behind_count: int = 0
    moved: str = ""  # the last takeover of its MAC, for the panel


@dataclass
class TrackerStats:
    datagrams: int = 0
    bad: int = 0  # malformed
    unknown: int = 0  # from an address that made no handshake
    out_of_order: int = 0
    refused: int = 0  # over the device limit, or over the per-address limit
    reconnects: int = 0
    handshakes_limited: int = 0  # over the per-address handshake rate
    forgotten: int = 0  # boards silent past forget_after, or evicted to make room
    jumps: int = 0  # packets numbered far ahead, not taken
    resyncs: int = 0
    takeovers: int = 0  # a known MAC from a new address (taken, or refused with pin)


class TrackerSet:
    """SlimeVR trackers, sans-I/O: datagrams and the time in; replies, orientations per joint out.

    ``joints``: the skeleton's joint names (frame order). ``assignments`` maps a tracker
    (MAC, sensor id) to a joint name, or with several ``performers`` to ``"performer/joint"``. A sensor is live while it sent a rotation in the last
    ``stale_after`` seconds; a device not heard from for ``timeout`` seconds is lost (its trackers
    stay assigned and come back when it does). The guards are the module's.
    """

    def __init__(self, joints, assignments: dict[TrackerId, str] | None = None, *, stale_after: float = 0.2,
                 timeout: float = 3.0, performers: list[str] | None = None, pin: bool = False,
                 forget_after: float = 30.0, per_address: int = 16, handshake_rate: float = 10.0,
                 max_devices: int = MAX_DEVICES) -> None:
        self.joints = list(joints)
        # Several performers (tracker sets): a tracker goes on "performer/joint".
        self.performers = list(performers) if performers and len(performers) > 1 else None
        self.targets = ([f"{p}/{j}" for p in self.performers for j in self.joints] if self.performers
                        else list(self.joints))
        self.stale_after = stale_after
        self.timeout = timeout
        self.pin = pin
        self.forget_after = max(forget_after, timeout)
        self.per_address = per_address
        self.handshake_rate = handshake_rate
        self.max_devices = max_devices
        self.devices: dict[tuple, _Device] = {}  # by address
        self._by_ident: dict[str, _Device] = {}
        self.assignments: dict[TrackerId, str] = {}
        for t, j in (assignments or {}).items():
            self.assign(t, j)
        self.stats = TrackerStats()
        self.user_resets: list[tuple[str, str]] = []  # (kind, tracker) asked by a tracker's button
        self._last_beat = -math.inf
        self._allowance: dict[str, TokenBucket] = {}  # address -> its handshakes

    # -- assignment ------------------------------------------------------------------------------
    def assign(self, tracker: TrackerId, joint: str | None) -> None:
        """Put a tracker on a joint (None: take it off); a joint holds one tracker."""
        if joint is not None and joint not in self.targets:
            hint = "a performer/joint such as " + self.targets[0] if self.performers else ", ".join(self.joints)
            raise HanimError(f"no joint {joint!r} in the skeleton ({hint})")
        self.assignments = {t: j for t, j in self.assignments.items() if t != tracker and j != joint}
        if joint is not None:
            self.assignments[tracker] = joint

    def _assigned(self, ident: str) -> bool:
        return any(i == ident for i, _ in self.assignments)

    # -- datagrams -------------------------------------------------------------------------------
    def feed(self, data: bytes, addr: tuple, now: float) -> list[tuple[bytes, tuple]]:
        """One datagram from ``addr``; returns the replies to send (bytes, address)."""
        self.stats.datagrams += 1
        try:
            number, packets = parse(data)
        except (ValueError, struct.error, UnicodeDecodeError):
            self.stats.bad += 1
            return []
        dev = self.devices.get(addr)
        out: list[tuple[bytes, tuple]] = []
        hello = next((p for p in packets if isinstance(p, Handshake)), None)
        if hello is not None:
            if not self._may_handshake(addr[0], now):
                self.stats.handshakes_limited += 1
                return []
            dev = self._handshake(hello, addr, now)
            if dev is None:
                return []
            out.append((HANDSHAKE_REPLY, addr))
        elif dev is None:
            self.stats.unknown += 1
            return []
        elif not self._in_order(dev, number):
            return []
        dev.last_heard, dev.heard = now, True
        for p in packets:
            if isinstance(p, Rotation):
                if p.data_type != 1 or not 0 <= p.sensor < MAX_SENSORS_PER_DEVICE:
                    continue
                s = dev.sensors.setdefault(p.sensor, _Sensor())
                s.quat, s.last = p.quat, now
                s.rotations += 1
            elif isinstance(p, SensorInfo):
                if 0 <= p.sensor < MAX_SENSORS_PER_DEVICE:
                    dev.sensors.setdefault(p.sensor, _Sensor()).status = p.status
                out.append((sensor_info_ack(p.sensor, p.status), addr))
            elif isinstance(p, Battery):
                if math.isfinite(p.level):
                    dev.battery = min(max(p.level, 0.0), 1.0)
            elif isinstance(p, Ping):
                pass
            elif isinstance(p, FeatureFlags):
                out.append((feature_flags_reply(), addr))
            elif isinstance(p, UserAction) and p.action in USER_RESETS:
                self.user_resets.append((USER_RESETS[p.action], dev.ident))
        return out

    def _in_order(self, dev: _Device, number: int) -> bool:
        """Whether a packet's number is one to take (module docstring); keeps the count."""
        if number == 0:  # a packet without a number
            return True
        if dev.number < number <= dev.number + NUMBER_JUMP:
            dev.number, dev.ahead, dev.behind_count = number, None, 0
            return True
        if number > dev.number + NUMBER_JUMP:
            if dev.ahead is not None and dev.ahead < number <= dev.ahead + NUMBER_JUMP:
                dev.number, dev.ahead, dev.behind_count = number, None, 0
                self.stats.resyncs += 1
                return True
            dev.ahead = number
            self.stats.jumps += 1
            return False
        # at or below the last number: a duplicate or a late packet, or a numbering that started again
        if dev.behind_count and dev.behind < number <= dev.behind + NUMBER_JUMP:
            dev.behind, dev.behind_count = number, dev.behind_count + 1
        else:
            dev.behind, dev.behind_count = number, 1
        if dev.behind_count >= RESYNC:
            dev.number, dev.ahead, dev.behind_count = number, None, 0
            self.stats.resyncs += 1
            log.info("SlimeVR tracker %s: its packet numbers started again (now %d); followed", dev.ident, number)
            return True
        self.stats.out_of_order += 1
        return False

    def _may_handshake(self, host: str, now: float) -> bool:
        """The per-address handshake rate (a token bucket, a burst of two seconds' worth)."""
        bucket = self._allowance.get(host)
        if bucket is None:
            if len(self._allowance) >= 4096:  # the addresses heard from in the last two seconds, no more
                self._allowance = {h: b for h, b in self._allowance.items() if now - b.at < 2.0}
            bucket = self._allowance[host] = TokenBucket(self.handshake_rate, 2.0 * self.handshake_rate)
        return bucket.take(now)

    def _handshake(self, h: Handshake, addr: tuple, now: float) -> _Device | None:
        ident = h.mac or f"{addr[0]}:{addr[1]}"
        dev = self._by_ident.get(ident)
        if dev is not None:
            if dev.addr != addr:
                old = dev.addr
                silent = now - dev.last_heard
                if self.pin and silent < self.timeout:
                    self.stats.takeovers += 1
                    log.warning("SlimeVR tracker %s: a handshake from %s:%d refused (pinned to %s:%d, heard "
                                "%.1f s ago)", ident, addr[0], addr[1], old[0], old[1], silent)
                    return None
                if silent < self.timeout:
                    self.stats.takeovers += 1
                    dev.moved = f"moved from {old[0]}:{old[1]} to {addr[0]}:{addr[1]} while live"
                    log.warning("SlimeVR tracker %s moved from %s:%d to %s:%d while its old address was live "
                                "(another device with its MAC? hanim-serve --pin-trackers refuses that)", ident,
                                old[0], old[1], addr[0], addr[1])
                self.devices.pop(dev.addr, None)
                dev.addr = addr
            self.stats.reconnects += 1
        else:
            if sum(1 for d in self._by_ident.values() if d.addr[0] == addr[0]) >= self.per_address \
                    and not self._assigned(ident) and not self._evict_idle(addr[0], now):
                self.stats.refused += 1
                return None
            if len(self._by_ident) >= self.max_devices and not self._make_room(ident, now):
                self.stats.refused += 1
                return None
            dev = _Device(ident, addr, h.firmware[:64], h.board, now)
            self._by_ident[ident] = dev
        dev.number, dev.last_heard, dev.firmware = 0, now, h.firmware[:64]
        dev.ahead, dev.behind_count, dev.heard = None, 0, True
        old = self.devices.get(addr)
        if old is not None and old is not dev:
            self.devices.pop(addr)
        self.devices[addr] = dev
        if h.protocol < 9 and h.mac is not None:  # old firmware sends no sensor info: it has sensor 0
            dev.sensors.setdefault(0, _Sensor())
        return dev

    def _idle(self, d: _Device, now: float) -> bool:
        """A board that shook hands and never sent a rotation, silent for a second: a real tracker streams
        at once, so this one is a handshake alone (a flood's, or one that went away)."""
        return now - d.last_heard > IDLE_AFTER and not any(s.rotations for s in d.sensors.values())

    def _evict_idle(self, host: str, now: float) -> bool:
        """An address at its limit of boards: forget its longest-silent idle unassigned one, if it has one.
        A flood of handshakes from one address kept a real tracker there out until the flood's boards were
        forgotten (27 s)."""
        idle = [d for d in self._by_ident.values()
                if d.addr[0] == host and not self._assigned(d.ident) and self._idle(d, now)]
        if not idle:
            return False
        self._forget(min(idle, key=lambda d: d.last_heard))
        return True

    def _make_room(self, ident: str, now: float) -> bool:
        """A full table: forget the longest-silent unassigned board that is lost or idle, or, for a MAC the
        assignments name, the longest-silent unassigned board at all."""
        unassigned = [d for d in self._by_ident.values() if not self._assigned(d.ident)]
        lost = [d for d in unassigned if now - d.last_heard > self.timeout or self._idle(d, now)]
        pool = lost or (unassigned if self._assigned(ident) else [])
        if not pool:
            return False
        self._forget(min(pool, key=lambda d: d.last_heard))
        return True

    def _forget(self, dev: _Device) -> None:
        self._by_ident.pop(dev.ident, None)
        if self.devices.get(dev.addr) is dev:
            self.devices.pop(dev.addr)
        self.stats.forgotten += 1

    def tick(self, now: float) -> list[tuple[bytes, tuple]]:
        """Every 0.5 s: heartbeats to the boards that sent something since the last (a tracker waits 3 s
        for one), and unassigned boards silent past ``forget_after`` forgotten."""
        if now - self._last_beat < 0.5:
            return []
        self._last_beat = now
        for d in [d for d in self._by_ident.values() if now - d.last_heard > self.forget_after]:
            if not self._assigned(d.ident):
                self._forget(d)
        out = []
        for d in self.devices.values():
            if d.heard and now - d.last_heard < self.timeout:
                out.append((heartbeat(), d.addr))
                d.heard = False
        return out

    # -- what the skeleton gets --------------------------------------------------------------------
    def joint_state(self, now: float, performer: str | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per joint (frame order) of one performer (with several): quaternions (n, 4), seen (n,) and
        live (n,) as bools."""
        n = len(self.joints)
        q = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
        seen = np.zeros(n, dtype=bool)
        live = np.zeros(n, dtype=bool)
        for (ident, sensor), target in self.assignments.items():
            who, _, joint = target.rpartition("/")
            if self.performers and who != performer:
                continue
            dev = self._by_ident.get(ident)
            s = dev.sensors.get(sensor) if dev else None
            if s is None or s.quat is None:
                continue
            k = self.joints.index(joint)
            q[k], seen[k] = s.quat, True
            live[k] = now - s.last <= self.stale_after and now - dev.last_heard <= self.timeout
        return q, seen, live

    def performers_of(self, ident: str) -> list[str]:
        """The performers a board's trackers are on (with several performers)."""
        return sorted({target.rpartition("/")[0] for (i, _), target in self.assignments.items() if i == ident})

    def trackers(self, now: float) -> list[dict]:
        """Every tracker known or assigned, for the page's panel: its id, joint, state, battery, and a
        warning when its MAC moved to another address while live."""
        rows = []
        known: set[TrackerId] = set()
        for dev in self._by_ident.values():
            lost = now - dev.last_heard > self.timeout
            for sid, s in sorted(dev.sensors.items()):
                t = (dev.ident, sid)
                known.add(t)
                joint = self.assignments.get(t)
                fresh = now - s.last <= self.stale_after
                state = ("lost" if lost else "error" if s.status == 2 else "live" if fresh else "stale"
                         if s.quat is not None else "waiting")
                row = {"id": tracker_key(t), "joint": joint, "state": state, "assigned": joint is not None,
                       "battery": None if dev.battery is None else round(dev.battery, 2),
                       "firmware": dev.firmware}
                if dev.moved:
                    row["warning"] = dev.moved
                rows.append(row)
        for t, joint in self.assignments.items():
            if t not in known:
                rows.append({"id": tracker_key(t), "joint": joint, "state": "not seen", "assigned": True,
                             "battery": None, "firmware": ""})
        return rows
