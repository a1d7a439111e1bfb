"""UDP plumbing shared by every input: which sources may send, the sockets, the bounded drain.

Sensor ports, the SlimeVR tracker port and the raw recorder all read their sockets the same way:
straight from the selector (at 1,500 datagrams a second the transport layer's bookkeeping shows),
every queued datagram per wake-up up to a bound, so one flooded port cannot starve the others
(:func:`drain`); datagrams from addresses outside the allowed sources (addresses or networks,
:class:`~.limits.SourceFilter`) are counted and dropped by whoever decides (the server's core).
"""

from __future__ import annotations

import logging
import socket
from typing import Callable


__all__ = ["udp_socket", "drain", "DRAIN_LIMIT"]

log = logging.getLogger(__name__)

DRAIN_LIMIT = 64  # datagrams read from one socket per wake-up


def udp_socket(host: str, port: int, buf_opt: int = socket.SO_RCVBUF, size: int = 1 << 20) -> socket.socket:
    """A non-blocking UDP socket bound to (host, port), with its receive (or send) buffer set."""
    sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, buf_opt, size)
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        # the port named: "Address already in use" alone did not say which of a suit's 15
        raise OSError(exc.errno, f"UDP {host}:{port}: {exc.strerror or exc}") from exc
    sock.setblocking(False)
    return sock


def drain(sock: socket.socket, handle: Callable[[bytes, tuple], None], limit: int = DRAIN_LIMIT,
          size: int = 4096) -> int:
    """Read what is queued on ``sock`` (at most ``limit`` datagrams) and hand each to ``handle(data, addr)``;
    returns how many were read."""
    n = 0
    for _ in range(limit):
        try:
            data, addr = sock.recvfrom(size)
        except (BlockingIOError, InterruptedError):
            break
        except OSError as exc:  # e.g. an ICMP error queued on the socket
            log.debug("UDP socket: %s", exc)
            break
        n += 1
        handle(data, addr)
    return n
