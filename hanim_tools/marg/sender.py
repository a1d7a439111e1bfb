"""Send a simulated raw MARG stream over UDP, paced like the real sensors (the I/O half of hanim-sim)."""

from __future__ import annotations

import logging
import socket
import time
from typing import Iterable

__all__ = ["UdpSender", "pace"]

log = logging.getLogger(__name__)


class UdpSender:
    """Send datagrams to ``host:base_port + offset`` from one socket.

    Send errors (a port with no listener answers with ICMP, which Linux
    reports on a later send) are counted, not raised: the sensors keep going.
    """

    def __init__(self, host: str, base_port: int) -> None:
        infos = socket.getaddrinfo(host, base_port, type=socket.SOCK_DGRAM)
        family, _, _, _, addr = infos[0]
        self.host = addr[0]
        self.base_port = base_port
        self.sock = socket.socket(family, socket.SOCK_DGRAM)
        self.sent = 0
        self.errors = 0

    def send(self, datagrams: Iterable[tuple[int, bytes]]) -> None:
        for offset, data in datagrams:
            try:
                self.sock.sendto(data, (self.host, self.base_port + offset))
                self.sent += 1
            except OSError as exc:
                self.errors += 1
                if self.errors == 1:
                    log.warning("sending to %s:%d failed (%s); counting further failures",
                                self.host, self.base_port + offset, exc.strerror)

    def close(self) -> None:
        self.sock.close()


def pace(start: float, index: int, period: float) -> None:
    """Sleep until ``start + index * period`` (perf_counter seconds); no sleep when period is 0."""
    if period <= 0:
        return
    delay = start + index * period - time.perf_counter()
    if delay > 0:
        time.sleep(delay)
