"""What feeds a server: one typed interface for every input, and the MARG sensors' sockets.

A :class:`Source` is started with the server's :class:`~.server.Feed` and hands it what arrives:
sensor datagrams (MARG suits: :class:`MargSensors`), frames made elsewhere (a replay, SlimeVR
trackers, a NATS edge), reset requests (a tracker's button), panel rows (its trackers), the state
of its own upstream. A source never holds the server, and the server's core decides what each
input means. Optional, by what a source can do:

* ``decides_resets = True`` and ``reset(performer, kind, by)``: resets of its performers are
  decided where its frames come from (an edge passes them to its origin);
* ``assign(tracker, joint)``: it has trackers a client may put on joints;
* ``ports``: the UDP ports it listens on, for the server's start-up line.
"""

from __future__ import annotations

import asyncio
import logging
import socket
from typing import Protocol

from hanim_tools.mutup.udp import drain, udp_socket

__all__ = ["Source", "MargSensors"]

log = logging.getLogger(__name__)


class Source(Protocol):
    async def start(self, feed) -> None:
        """Begin: open what it reads, and hand the feed what arrives from now on."""

    async def close(self) -> None:
        """Stop and release what it opened."""


class MargSensors:
    """The MARG suits' sensor ports: for each performer, one UDP port per sensor (layouts 'sensor',
    'compact') or one for the suit ('frame'), from its first sensor port. Every datagram goes to the
    core as it came (which decodes it, and refuses sources outside the allowed ones)."""

    def __init__(self) -> None:
        self.ports: list[int] = []
        self._socks: list[socket.socket] = []
        self._loop: asyncio.AbstractEventLoop | None = None
        self._batch: list[tuple] = []  # (performer, port index, data, address) read in this turn of the loop
        self._flush_due = False

    async def start(self, feed) -> None:
        cfg = feed.config
        self._loop = asyncio.get_running_loop()
        per_suit = cfg.n_sensors if cfg.layout in ("sensor", "compact") else 1
        try:
            for pid, spec in enumerate(feed.performer_specs()):
                for k in range(per_suit):
                    port = spec.sensor_port + k
                    sock = udp_socket(cfg.sensor_bind, port)
                    self._socks.append(sock)
                    self.ports.append(port)
                    self._loop.add_reader(sock.fileno(), self._readable, sock, feed, pid, k)
        except OSError:
            await self.close()
            raise

    def _readable(self, sock: socket.socket, feed, pid: int, k: int) -> None:
        # What every readable port holds in this turn of the loop goes to the core as one batch, after the
        # last port's callback: one call, one set of actions and one timer for the suits' instant, where a
        # call per datagram (1,500 a second a performer) cost more than the decoding.
        batch = self._batch
        drain(sock, lambda data, addr: batch.append((pid, k, data, addr)))
        if not self._flush_due:
            self._flush_due = True
            self._loop.call_soon(self._flush, feed)

    def _flush(self, feed) -> None:
        batch, self._batch, self._flush_due = self._batch, [], False
        if batch:
            feed.sensor_datagrams(batch)

    async def close(self) -> None:
        for sock in self._socks:
            if self._loop is not None:
                self._loop.remove_reader(sock.fileno())
            sock.close()
        self._socks.clear()
