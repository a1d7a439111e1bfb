"""The asyncio side of SlimeVR input: a UDP socket on port 6969, a source of a MUTUP server.

The trackers' orientations are fused already, so the server's estimator is skipped: this input
keeps a :class:`~.trackers.TrackerSet`, answers the trackers, and hands the server each assigned
joint's latest orientation per tick (the server's rate) for each performer; the server's body solves
the pose (joints without a tracker follow its rules). A joint whose tracker fell silent is stale, one
without a tracker not seen. Buttons on a tracker ask
for its performer's resets; a client's ``assign`` puts a tracker on a joint, and the assignments
are written back to the trackers file.
"""

from __future__ import annotations

import asyncio
import logging
import socket
import time
from pathlib import Path

import numpy as np

from hanim_tools import files
from hanim_tools.adapters import cancel_and_wait
from hanim_tools.adapters.slimevr import PORT, dump_assignments, parse_tracker_id
from hanim_tools.adapters.trackers import TrackerSet
from hanim_tools.errors import HanimError
from hanim_tools.mutup import datagrams as D
from hanim_tools.mutup.limits import SourceFilter
from hanim_tools.mutup.udp import drain, udp_socket

__all__ = ["SlimeVRInput"]

log = logging.getLogger(__name__)


class SlimeVRInput:
    """SlimeVR trackers as the source of a server's performers (one tracker set each)."""

    def __init__(self, *, bind: str = "0.0.0.0", port: int = PORT, assignments=None,
                 save_path: str | Path | None = None, pin: bool = False) -> None:
        self.bind, self.port = bind, port
        self.pin = pin
        self.assignments = assignments
        self.save_path = Path(save_path) if save_path else None
        self.trackers: TrackerSet | None = None
        self.sock: socket.socket | None = None
        self.ports: list[int] = []
        self._feed = None
        self._sources: SourceFilter | None = None
        self._task: asyncio.Task | None = None
        self.counter = 0
        self.sent_errors = 0

    async def start(self, feed) -> None:
        cfg = feed.config
        self._feed = feed
        self._sources = SourceFilter(cfg.sensor_sources)
        self.rate = cfg.rate_hz
        self.trackers = TrackerSet(cfg.names, self.assignments, stale_after=cfg.stale_after,
                                   performers=feed.roster.names, pin=self.pin)
        try:
            sock = udp_socket(self.bind, self.port)
        except OSError as exc:
            raise HanimError(f"cannot listen for SlimeVR trackers on {self.bind}:{self.port}: "
                             f"{exc.strerror or exc}") from exc
        self.sock = sock
        self.port = sock.getsockname()[1]
        self.ports = [self.port]
        asyncio.get_running_loop().add_reader(sock.fileno(), self._readable)
        self._task = asyncio.ensure_future(self._clock())
        log.info("SlimeVR trackers on UDP %s:%d, from %s; %d assigned", self.bind, self.port,
                 ", ".join(self._sources), len(self.trackers.assignments))

    async def close(self) -> None:
        await cancel_and_wait(self._task)
        if self.sock is not None:
            asyncio.get_running_loop().remove_reader(self.sock.fileno())
            self.sock.close()
            self.sock = None

    # -- the trackers' datagrams -------------------------------------------------------------------
    def _readable(self) -> None:
        now = time.monotonic()
        drain(self.sock, lambda data, addr: self._datagram(data, addr, now), size=2048)
        roster = self._feed.roster
        for kind, ident in self.trackers.user_resets:
            names = self.trackers.performers_of(ident) if self.trackers.performers else []
            for pid in ([roster.id_of(n) for n in names] or roster.ids[:1]):
                if pid is not None:
                    self._feed.request_reset(pid, kind, f"tracker {ident}")
        self.trackers.user_resets.clear()

    def _datagram(self, data: bytes, addr: tuple, now: float) -> None:
        if addr[0] not in self._sources:
            self._feed.rejected()
            return
        known = addr in self.trackers.devices
        self._send(self.trackers.feed(data, addr, now))
        if not known and addr in self.trackers.devices:
            dev = self.trackers.devices[addr]
            log.info("SlimeVR tracker %s (firmware %s) connected from %s:%d", dev.ident, dev.firmware or "?",
                     *addr[:2])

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
        last_rows = None
        roster = self._feed.roster
        while True:
            nxt += period
            await asyncio.sleep(max(0.0, nxt - time.monotonic()))
            now = time.monotonic()
            if now - nxt > 1.0:  # fell far behind (a suspended machine): start the clock afresh
                nxt = now
            self._send(self.trackers.tick(now))
            states = {pid: self.trackers.joint_state(now, name) for pid, name in roster.members}
            idle = 0 if any(st[2].any() for st in states.values()) else idle + 1
            rows = self.trackers.trackers(now)
            if rows != last_rows:  # the rows the server's next panel sends
                last_rows = rows
                self._feed.panel(rows)
            if idle and idle % max(1, int(self.rate / 10)):
                continue  # nothing live: a frame every 0.1 s says so
            self.counter = (self.counter + 1) & 0xFFFF
            for pid, (q, seen, live) in states.items():
                status = np.where(~seen, D.STATUS_NOT_SEEN, np.where(live, 0, D.STATUS_STALE)).astype(np.uint8)
                self._feed.orientations(pid, q, status, self.counter)  # the body is solved by the server

    # -- what the server asks ---------------------------------------------------------------------
    def panel(self) -> list[dict]:
        return self.trackers.trackers(time.monotonic())

    def assign(self, tracker: str, joint: str | None) -> None:
        self.trackers.assign(parse_tracker_id(tracker), joint)
        if self.save_path is not None:
            files.write_bytes(self.save_path, dump_assignments(self.trackers.assignments).encode())
        self._feed.panel(self.panel(), push=True)
