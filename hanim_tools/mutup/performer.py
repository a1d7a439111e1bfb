"""One performer's side of the server's core: its body, solved once here for every client.

The sensors of its suit are decoded and estimated into its hub, or orientations come fused from
elsewhere (trackers, an older recording); either way the performer's :class:`~hanim_tools.motion.body.Body`
solves the pose (the resets, the joints' rotations, the rules for joints without a sensor, the root's
place) and each frame carries it, so every client, page, recorder and edge sees the same calibrated
body from its first frame. Frames made by another server (an edge's origin, a recording of this
version) already carry their pose and are passed on as they are."""

from __future__ import annotations

import numpy as np

from hanim_tools import quat
from hanim_tools.errors import ProtocolError
from hanim_tools.marg.bank import SensorBank
from hanim_tools.marg.frames import CounterClock, Decoder
from hanim_tools.motion.body import Body, FilterParams
from hanim_tools.motion.proportions import ANDY_HEIGHT, SEGMENTS, BodyDescription
from hanim_tools.mutup import datagrams as D
from hanim_tools.mutup import events as E
from hanim_tools.mutup.config import PerformerSpec, ServerConfig
from hanim_tools.mutup.hub import Hub, HubConfig, Instant
from hanim_tools.mutup.limits import TokenBucket
from hanim_tools.mutup.resets import ResetScheduler
from hanim_tools.skeleton import ANDY15_NAMES, ANDY15_PARENTS

__all__ = ["Performer"]

LOST_AFTER = 1.0  # seconds stale after which a sensor is taken as gone (its joint inferred again)


class Performer:
    """One performer's side of the core: its hub (sensors decoded here) or the frames made elsewhere."""

    def __init__(self, pid: int, spec: PerformerSpec, cfg: ServerConfig) -> None:
        self.pid = pid
        self.name = spec.name
        self.sensor_port = spec.sensor_port
        cal = spec.calibration if spec.calibration is not None else cfg.calibration
        self.sensors = cfg.layout != "none"
        # Without sensor ports the bank estimates nothing; the welcome names the source's estimator.
        self.bank = SensorBank(cal, cfg.rate_hz, estimator=cfg.estimator if self.sensors else "quest",
                               n_sensors=cfg.n_sensors)
        self.hub = Hub(self.bank, HubConfig(cfg.n_sensors, cfg.stale_after, cfg.coalesce, cfg.heartbeat))
        self.description = spec.body or cfg.body or BodyDescription()
        andy = tuple(cfg.names) == ANDY15_NAMES and tuple(cfg.parents) == ANDY15_PARENTS
        offsets = self.description.offsets() if andy and cfg.root_motion else None
        smoothing = cfg.smoothing if spec.smoothing is None else spec.smoothing
        prediction = cfg.prediction if spec.prediction is None else spec.prediction
        self.body = Body(cfg.names, cfg.parents, offsets, rate=cfg.rate_hz, filter=FilterParams(smoothing, prediction))
        self._shape = spec.shape
        self.rate_hz = cfg.rate_hz
        self._last_counter: int | None = None
        self.resets = ResetScheduler(cfg.reset_delay, cfg.reset_when_still, cfg.reset_still_timeout)
        self.upstream_resets = False  # True: its source decides resets (an edge: the origin's countdown)
        clock = CounterClock()  # compact samples carry 4 counter bits: one clock for the suit's streams
        n_ports = cfg.n_sensors if cfg.layout in ("sensor", "compact") else 1
        self.decoders = [] if not self.sensors else [
            Decoder(k, clock) if cfg.layout == "compact" else Decoder() for k in range(n_ports)]
        self.published_seq = 0
        self.published = 0
        n = cfg.n_sensors
        self.quats = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))  # frames made elsewhere: the latest of each sensor
        self.status = np.full(n, D.STATUS_NOT_SEEN, dtype=np.uint8)
        self.heard = -float("inf")
        self.rows: list[dict] = []  # the panel rows its source gave
        self.stale_after = cfg.stale_after
        self.n_sensors = n
        self._stale_run: np.ndarray | None = None  # consecutive frames each sensor has been stale
        # its share of the intake: four times what its suit sends (every sensor at the rate, a sample a datagram)
        share = 4.0 * cfg.n_sensors * cfg.rate_hz
        self.intake = TokenBucket(share, share)

    @property
    def next_seq(self) -> int:
        """The sequence number this performer's next frame will have (a reset taken now is its first)."""
        return self.hub.seq if self.sensors else (self.published_seq + 1) & 0xFFFFFFFF

    @property
    def frames_out(self) -> int:
        return self.hub.frames if self.sensors else self.published

    @property
    def calibrated(self) -> bool:
        return not self.bank.nominal

    @property
    def shape(self) -> E.BodyShape:
        """The body as the welcome states it: as its origin stated it (frames made elsewhere), or this one's."""
        if self._shape is None:  # made once: every welcome states it (a crowd's 1,000 logins made it 1,000 times)
            d = self.description
            off = self.body.offsets
            self._shape = E.BodyShape(round(d.height or ANDY_HEIGHT, 4),
                                      tuple((k, round(d.length(k), 4)) for k in SEGMENTS),
                                      None if off is None else tuple(tuple(round(float(v), 6) for v in o) for o in off))
        return self._shape

    # -- the body -----------------------------------------------------------------------------------
    def _dt(self, counter: int) -> float:
        """Seconds since the last instant by the sensors' sample counter (16 bits); 0 for the same one."""
        if self._last_counter is None:
            self._last_counter = counter
            return 1.0 / self.rate_hz
        steps = (counter - self._last_counter) & 0xFFFF
        self._last_counter = counter
        if steps > 50:  # a restarted sender, or a long silence: one sample period
            steps = 1
        return steps / self.rate_hz

    # -- its sensors: datagrams in, frames out (decoded, grouped by instant in the hub, solved, encoded) -----
    def take_datagram(self, port_index: int, data: bytes, now: float, now_us: int) -> list[bytes]:
        """A datagram of sensor port ``port_index`` of this performer's suit: the frames it completes."""
        samples = self.decoders[port_index].feed(data)
        return [self._solved(i) for i in self.hub.add(samples, now, now_us)] if samples else []

    def tick(self, now: float, now_us: int) -> list[bytes]:
        """The frames due at ``now`` (an instant past its coalescing time, a heartbeat)."""
        return [self._solved(i) for i in self.hub.tick(now, now_us)]

    def _solved(self, i: Instant) -> bytes:
        force = quat.rotate(i.quats, i.acc)  # each sensor's specific force in the earth frame (NaN: none yet)
        return self.pose_frame(i.seq, i.counter, i.timestamp_us, i.quats, i.bits, i.angular_speed, force)

    def pose_frame(self, seq: int, counter: int, us: int, quats: np.ndarray, bits: np.ndarray,
                   angular_speed=None, force=None) -> bytes:
        """A frame of this performer with its body's pose, solved from the sensors' orientations."""
        # A sensor is there while it is heard: one stale for a second (LOST_AFTER) is taken as gone, and its
        # joint follows the body's rules again. One stray datagram to an unworn sensor's port made that
        # joint "tracked" for ever, never inferred, and hanim-stream --reset waited for it for ever.
        stale = (bits & D.STATUS_STALE) != 0
        if self._stale_run is None or len(self._stale_run) != len(bits):
            self._stale_run = np.zeros(len(bits), dtype=np.int64)
        self._stale_run = np.where(stale, self._stale_run + 1, 0)
        present = ((bits & D.STATUS_NOT_SEEN) == 0) & (self._stale_run < LOST_AFTER * self.rate_hz)
        dt = self._dt(counter)
        pose = self.body.solve(quats, present, dt, angular_speed, force)
        bits = bits.copy()
        bits[pose.inferred] |= D.STATUS_INFERRED
        for k, on in zip(self.body.ankles, pose.contact):
            if on and k is not None:
                bits[k] |= D.STATUS_CONTACT
        return D.encode_frame(seq, counter, us, quats, bits, performer=self.pid, local=pose.local, root=pose.root,
                              calibrated=pose.calibrated)

    def take_orientations(self, quats: np.ndarray, status: np.ndarray, counter: int, us: int,
                          now: float) -> bytes:
        """Orientations fused elsewhere (trackers, an older recording's frames): one frame of the body."""
        self.published_seq = (self.published_seq + 1) & 0xFFFFFFFF
        self.published += 1
        self.heard = now
        self.quats, self.status = np.asarray(quats, dtype=float), np.asarray(status, dtype=np.uint8)
        return self.pose_frame(self.published_seq, counter, us, self.quats, self.status)

    def take_frames(self, frames: list[bytes], now: float, renumber: bool) -> list[bytes]:
        """Frames made elsewhere, as this performer's (its byte 5), numbered here (``renumber``) or as
        they came; the latest sensor state is kept from the last."""
        out = []
        for f in frames:
            if len(f) > 5 and f[5] != self.pid:
                f = f[:5] + bytes((self.pid,)) + f[6:]
            if renumber:
                self.published_seq = (self.published_seq + 1) & 0xFFFFFFFF
                f = D.restamp(f, self.published_seq)
            else:
                self.published_seq = int.from_bytes(f[6:10], "little")
            out.append(f)
        if out:
            self.published += len(out)
            self.heard = now
            try:
                last = D.decode_frame(out[-1], self.n_sensors)
                self.quats, self.status = last.quats, last.status
            except ProtocolError:
                pass
        return out

    def latest(self, now: float, within: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The latest sensor orientations (n, 4) and which are live: each MARG sensor heard from within
        ``within`` seconds (default the stale time)."""
        if self.sensors:
            return self.hub.quats, now - self.hub.last_seen <= (self.stale_after if within is None else within)
        live = (self.status & (D.STATUS_STALE | D.STATUS_NOT_SEEN)) == 0
        if now - self.heard > self.stale_after:
            live = np.zeros_like(live)
        return self.quats, live

    def stale(self, now: float) -> list[int]:
        if self.sensors:
            return self.hub.stale(now)
        return [int(k) for k in np.flatnonzero(~self.latest(now)[1])]

    def panel(self, now: float, names, single: bool) -> list[dict]:
        """Its rows of the sensor panel: each MARG sensor's state, or the rows its source gave."""
        if not self.sensors:
            return list(self.rows)
        rows = []
        for k, joint in enumerate(names):
            seen = self.hub.last_seen[k]
            state = "not seen" if seen == -float("inf") else "live" if now - seen <= self.stale_after else "stale"
            ident = f"sensor {k}" if single else f"{self.name} {k}"
            rows.append({"id": ident, "joint": joint, "state": state, "assigned": True, "battery": None})
        return rows

