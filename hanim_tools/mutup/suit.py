"""One performer's data path in the server: a suit of sensors, or an input that publishes frames.

A :class:`Suit` owns what one performer's frames come from: the sensor sockets and their
decoders, the hub that calibrates, estimates and makes one shared frame per instant, and the
reset scheduler (a reset is one performer's). A suit with layout ``none`` has no sensor ports:
its frames come through :meth:`Suit.publish` from an input (SlimeVR trackers, a replay, an
edge fed by NATS), which may also be its ``source`` (``latest()``, ``panel()``, ``assign()``).
Every frame a suit sends carries its performer id (the frame's byte 5); the server sends it to
the clients that follow that performer.
"""

from __future__ import annotations

import asyncio
import logging
import socket
import time

import numpy as np

from hanim_tools.marg.bank import SensorBank
from hanim_tools.marg.calibration import Calibration
from hanim_tools.marg.frames import CounterClock, Decoder
from hanim_tools.mutup.hub import Hub, HubConfig
from hanim_tools.mutup.resets import ResetScheduler, Take

__all__ = ["Suit", "PERFORMER_BYTE"]

log = logging.getLogger(__name__)

PERFORMER_BYTE = 5  # the frame header's byte that names its performer (see datagrams)


class Suit:
    def __init__(self, server, pid: int, name: str, *, sensor_port: int, layout: str,
                 calibration: Calibration | None) -> None:
        c = server.cfg
        self.server = server
        self.pid = pid
        self.name = name
        self.sensor_port = sensor_port
        self.layout = layout
        # Without sensor ports the bank estimates nothing; the welcome names the source's estimator.
        self.bank = SensorBank(calibration, c.rate_hz, estimator=c.estimator if layout != "none" else "quest",
                               n_sensors=c.n_sensors)
        self.hub = Hub(self.bank, HubConfig(c.n_sensors, c.stale_after, c.coalesce, c.heartbeat, performer=pid))
        self.resets = ResetScheduler(c.reset_delay, c.reset_when_still, c.reset_still_timeout)
        self.source = None
        self.decoders: dict[int, Decoder] = {}
        self._socks: list[socket.socket] = []
        self._timer: asyncio.TimerHandle | None = None
        self._timer_when = 0.0
        self._reset_task: asyncio.Task | None = None
        self._published_seq = 0
        self._published_frames = 0
        self._closed = False

    def __repr__(self) -> str:
        return f"performer {self.pid} ({self.name})"

    # -- sensors -----------------------------------------------------------------------------------
    def ports(self) -> list[int]:
        c = self.server.cfg
        if self.layout in ("sensor", "compact"):
            return [self.sensor_port + k for k in range(c.n_sensors)]
        return [] if self.layout == "none" else [self.sensor_port]

    def start(self, open_socket) -> list[int]:
        loop = asyncio.get_running_loop()
        clock = CounterClock()  # compact samples carry 4 counter bits: one clock for the suit's streams
        ports = self.ports()
        for k, port in enumerate(ports):
            # Sensor sockets are read straight from the selector, all queued datagrams per
            # wake-up: at 1,500 datagrams a second the transport layer's cost shows.
            sock = open_socket(port)
            decoder = Decoder(k, clock) if self.layout == "compact" else Decoder()
            self.decoders[port] = decoder
            loop.add_reader(sock.fileno(), self._readable, sock, decoder)
            self._socks.append(sock)
        self._schedule()
        return ports

    def close(self) -> None:
        self._closed = True
        loop = asyncio.get_running_loop()
        for sock in self._socks:
            loop.remove_reader(sock.fileno())
            sock.close()
        self._socks.clear()
        if self._timer is not None:
            self._timer.cancel()
        if self._reset_task is not None:
            self._reset_task.cancel()

    def _readable(self, sock: socket.socket, decoder: Decoder) -> None:
        server = self.server
        for _ in range(64):  # bounded, so one flooded port cannot starve the others
            try:
                data, addr = sock.recvfrom(4096)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:  # e.g. an ICMP error queued on the socket
                log.debug("sensor socket: %s", exc)
                break
            if addr[0] not in server._sources:
                server.stats.rejected_sensor_datagrams += 1
                continue
            samples = decoder.feed(data)
            if samples:
                self._send(self.hub.add(samples, time.monotonic(), time.time_ns() // 1000))
        self._schedule()

    def _schedule(self) -> None:
        """Arm the one timer at the hub's next deadline, unless it is armed for earlier already
        (an early wake-up finds nothing due and re-arms)."""
        if self.layout == "none" or self._closed:
            return  # no sensors: no stale sensors to report, no heartbeat frames of its own
        when = self.hub.next_deadline()
        if self._timer is not None:
            if self._timer_when <= when:
                return
            self._timer.cancel()
        loop = asyncio.get_running_loop()
        self._timer_when = when
        self._timer = loop.call_at(loop.time() + max(0.0, when - time.monotonic()), self._on_timer)

    def _on_timer(self) -> None:
        self._timer = None
        if self._closed:
            return
        self._send(self.hub.tick(time.monotonic(), time.time_ns() // 1000))
        self._schedule()

    def _send(self, frames: list[bytes]) -> None:
        for ev in self.hub.take_events():
            name = self.server.cfg.names[ev.sensor]
            if ev.state == "invalid":
                log.warning("%s: sensor %d (%s): degenerate samples rejected; its estimate is held", self, ev.sensor,
                            name)
            elif ev.state == "stale":
                log.info("%s: sensor %d (%s) is stale", self, ev.sensor, name)
        self.server._send_frames(frames, self.pid)

    # -- frames from elsewhere ---------------------------------------------------------------------
    def publish(self, frames: list[bytes]) -> None:
        """Frames made elsewhere (encoded data datagrams), sent as this performer's."""
        if not frames:
            return
        pid = self.pid
        frames = [f if len(f) <= PERFORMER_BYTE or f[PERFORMER_BYTE] == pid
                  else f[:PERFORMER_BYTE] + bytes((pid,)) + f[PERFORMER_BYTE + 1:] for f in frames]
        self._published_seq = int.from_bytes(frames[-1][6:10], "little")
        self._published_frames += len(frames)
        self.server._send_frames(frames, pid)

    @property
    def frames_out(self) -> int:
        return self._published_frames if self.layout == "none" else self.hub.frames

    @property
    def seq(self) -> int:
        """The sequence number of this performer's newest frame."""
        return self._published_seq if self.layout == "none" else self.hub.seq

    @property
    def calibrated(self) -> bool:
        return not self.bank.nominal

    def latest(self, now: float) -> tuple[np.ndarray, np.ndarray]:
        """The sensors' latest orientations (n, 4) and which are live."""
        if self.source is not None:
            return self.source.latest()
        return self.hub.quats, now - self.hub.last_seen <= self.server.cfg.stale_after

    def stale(self, now: float) -> list[int]:
        if self.source is not None:
            return [int(k) for k in np.flatnonzero(~self.source.latest()[1])]
        return self.hub.stale(now)

    def panel(self, now: float) -> list[dict]:
        """The sensor panel: the input's trackers, or each MARG sensor's state."""
        if self.source is not None:
            return self.source.panel()
        c = self.server.cfg
        rows = []
        for k, joint in enumerate(c.names):
            seen = self.hub.last_seen[k]
            state = "not seen" if seen == -float("inf") else "live" if now - seen <= c.stale_after else "stale"
            ident = f"sensor {k}" if len(self.server.suits) == 1 else f"{self.name} {k}"
            rows.append({"id": ident, "joint": joint, "state": state, "assigned": True, "battery": None})
        return rows

    # -- resets ------------------------------------------------------------------------------------
    def request_reset(self, kind: str, by: str, now: float | None = None) -> None:
        if self.source is not None and hasattr(self.source, "reset"):
            self.source.reset(kind, by)  # an edge: the origin's countdown decides, for every edge
            return
        self.reset_actions(self.resets.request(kind, by, time.monotonic() if now is None else now))

    def reset_actions(self, actions: list) -> None:
        server = self.server
        of = f" of {self.name}" if len(server.suits) > 1 else ""
        for a in actions:
            if isinstance(a, Take):
                log.info("%s reset%s by %s taken at frame %d", a.kind, of, a.by, self.seq)
                server.relay_reset(self.seq, a.by, a.kind, self.pid)
                continue
            if a.state == "cancelled":
                log.info("%s reset%s by %s cancelled: %s", a.kind, of, a.by, a.reason)
            elif a.state == "waiting":
                log.info("%s reset%s by %s waits for the body to keep still", a.kind, of, a.by)
            server.tell_pending(a, self.pid)
        if self.resets.pending and (self._reset_task is None or self._reset_task.done()):
            self._reset_task = asyncio.ensure_future(self._reset_clock())

    async def _reset_clock(self) -> None:
        while self.resets.pending:
            await asyncio.sleep(0.05)
            now = time.monotonic()
            quats, live = self.latest(now)
            self.reset_actions(self.resets.poll(now, quats, live))
