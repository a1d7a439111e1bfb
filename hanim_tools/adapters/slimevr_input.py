"""The asyncio side of SlimeVR input: a UDP socket on port 6969 feeding a MUTUP server.

The trackers' orientations are fused already, so the server's estimator is skipped: this input
keeps a :class:`~.slimevr.TrackerSet`, answers the trackers, and publishes one MUTUP frame per
tick (the server's rate) with each assigned joint's latest orientation through
:meth:`MutupServer.publish`. A joint whose tracker fell silent is stale, one without a tracker
not seen. Buttons on a tracker ask the server for its resets; a client's ``assign`` puts a
tracker on a joint, and the assignments are written back to the trackers file.
"""

from __future__ import annotations

import asyncio
import logging
import socket
import time
from pathlib import Path

import numpy as np

from hanim_tools import files
from hanim_tools.errors import HanimError
from hanim_tools.adapters import cancel_and_wait
from hanim_tools.mutup import datagrams as D
from hanim_tools.adapters.slimevr import PORT, TrackerSet, dump_assignments, parse_tracker_id

__all__ = ["SlimeVRInput"]

log = logging.getLogger(__name__)


class SlimeVRInput:
    def __init__(self, server, *, bind: str = "0.0.0.0", port: int = PORT, assignments=None,
                 save_path: str | Path | None = None) -> None:
        self.server = server
        self.bind, self.port = bind, port
        self.trackers = TrackerSet(server.cfg.names, assignments, stale_after=server.cfg.stale_after,
                                   performers=[suit.name for suit in server.suits])
        self.save_path = Path(save_path) if save_path else None
        self.rate = server.cfg.rate_hz
        self.sock: socket.socket | None = None
        self._task: asyncio.Task | None = None
        self.seq = {suit.pid: 0 for suit in server.suits}
        self.counter = 0
        self.sent_errors = 0

    async def start(self) -> None:
        sock = socket.socket(socket.AF_INET6 if ":" in self.bind else socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            sock.bind((self.bind, self.port))
        except OSError as exc:
            sock.close()
            raise HanimError(f"cannot listen for SlimeVR trackers on {self.bind}:{self.port}: "
                             f"{exc.strerror or exc}") from exc
        sock.setblocking(False)
        self.sock = sock
        self.port = sock.getsockname()[1]
        asyncio.get_running_loop().add_reader(sock.fileno(), self._readable)
        for suit in self.server.suits:
            suit.source = _SuitView(self, suit)
        self._task = asyncio.ensure_future(self._clock())
        log.info("SlimeVR trackers on UDP %s:%d, from %s; %d assigned", self.bind, self.port,
                 ", ".join(self.server._sources), len(self.trackers.assignments))

    async def close(self) -> None:
        await cancel_and_wait(self._task)
        if self.sock is not None:
            asyncio.get_running_loop().remove_reader(self.sock.fileno())
            self.sock.close()
            self.sock = None

    # -- the trackers' datagrams -------------------------------------------------------------------
    def _readable(self) -> None:
        now = time.monotonic()
        for _ in range(64):  # bounded per wake-up
            try:
                data, addr = self.sock.recvfrom(2048)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:
                log.debug("tracker socket: %s", exc)
                break
            if addr[0] not in self.server._sources:
                self.server.stats.rejected_sensor_datagrams += 1
                continue
            known = addr in self.trackers.devices
            self._send(self.trackers.feed(data, addr, now))
            if not known and addr in self.trackers.devices:
                dev = self.trackers.devices[addr]
                log.info("SlimeVR tracker %s (firmware %s) connected from %s:%d", dev.ident, dev.firmware or "?",
                         *addr[:2])
        for kind, ident in self.trackers.user_resets:
            names = self.trackers.performers_of(ident) if self.trackers.performers else []
            for suit in ([self.server.suit(n) for n in names] or self.server.suits[:1]):
                self.server.request_reset(kind, f"tracker {ident}", suit.pid)
        self.trackers.user_resets.clear()

    def _send(self, replies) -> None:
        for data, addr in replies:
            try:
                self.sock.sendto(data, addr)
            except OSError:
                self.sent_errors += 1

    # -- frames ------------------------------------------------------------------------------------
    async def _clock(self) -> None:
        period = 1.0 / self.rate
        nxt = time.monotonic()
        idle = 0
        while True:
            nxt += period
            await asyncio.sleep(max(0.0, nxt - time.monotonic()))
            now = time.monotonic()
            if now - nxt > 1.0:  # fell far behind (a suspended machine): start the clock afresh
                nxt = now
            self._send(self.trackers.tick(now))
            states = {suit.pid: self.trackers.joint_state(now, suit.name) for suit in self.server.suits}
            idle = 0 if any(st[2].any() for st in states.values()) else idle + 1
            if idle and idle % max(1, int(self.rate / 10)):
                continue  # nothing live: a frame every 0.1 s says so
            self.counter = (self.counter + 1) & 0xFFFF
            stamp = time.time_ns() // 1000
            for pid, (q, seen, live) in states.items():
                status = np.where(~seen, D.STATUS_NOT_SEEN, np.where(live, 0, D.STATUS_STALE)).astype(np.uint8)
                self.seq[pid] = (self.seq[pid] + 1) & 0xFFFFFFFF
                self.server.suits[pid].publish([D.encode_frame(self.seq[pid], self.counter, stamp, q, status,
                                                               flags=pid)])

    # -- what the server asks ---------------------------------------------------------------------
    def latest(self, performer: str | None = None) -> tuple[np.ndarray, np.ndarray]:
        q, _, live = self.trackers.joint_state(time.monotonic(), performer)
        return q, live

    def panel(self) -> list[dict]:
        return self.trackers.trackers(time.monotonic())

    def assign(self, tracker: str, joint: str | None) -> None:
        self.trackers.assign(parse_tracker_id(tracker), joint)
        if self.save_path is not None:
            files.write_bytes(self.save_path, dump_assignments(self.trackers.assignments).encode())


class _SuitView:
    """One performer's side of the trackers, as its suit's source. The first performer's view lists
    every tracker on the panel (the panel is the server's, not a performer's)."""

    def __init__(self, source: SlimeVRInput, suit) -> None:
        self.source, self.suit = source, suit

    def latest(self):
        return self.source.latest(self.suit.name)

    def panel(self) -> list[dict]:
        return self.source.panel() if self.suit.pid == 0 else []

    def assign(self, tracker: str, joint: str | None) -> None:
        self.source.assign(tracker, joint)
