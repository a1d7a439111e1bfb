"""The MUTUP client (asyncio layer around :mod:`.protocol`).

:class:`MutupClient` connects over TCP, answers the challenge, proves its
UDP address by sending the cookie from its own UDP socket (again every
second, which also keeps a NAT mapping open), and yields the frames it
receives. When the server goes away it reconnects with exponential backoff
and resumes; frames older than the newest seen are dropped and gaps counted
(:class:`~.protocol.FrameReceiver`).
"""

from __future__ import annotations

import asyncio
import logging
import socket
from dataclasses import dataclass
from typing import AsyncIterator

from ..errors import HanimError, ProtocolError
from . import protocol as P

__all__ = ["MutupClient", "ClientStats", "AuthError"]

log = logging.getLogger(__name__)


class AuthError(HanimError):
    """The server refused us for a reason retrying will not fix (authentication, version)."""


@dataclass
class ClientStats:
    connects: int = 0
    reconnects: int = 0
    busy: int = 0
    queue_drops: int = 0


class _Datagrams(asyncio.DatagramProtocol):
    def __init__(self, client: MutupClient) -> None:
        self.client = client

    def datagram_received(self, data: bytes, addr) -> None:
        self.client._datagram(data)

    def error_received(self, exc: Exception) -> None:
        log.debug("UDP error: %s", exc)


class MutupClient:
    """Frames from a hanim-serve; ``async for frame in client.frames(): ...``.

    ``reconnect``: keep trying (backoff 0.5 s doubling to ``max_backoff``)
    when the server is unreachable, busy or goes away.
    """

    def __init__(self, host: str, port: int = 7000, *, name: str = "hanim-stream", secret: bytes | None = None,
                 reconnect: bool = True, max_backoff: float = 8.0, queue_size: int = 256,
                 multicast: bool = False) -> None:
        self.host = host
        self.port = port
        self.name = name
        self.secret = secret
        self.reconnect = reconnect
        self.max_backoff = max_backoff
        self.multicast = multicast
        self.multicast_joined = False
        self.receiver = P.FrameReceiver()
        self.stats = ClientStats()
        self.welcome: dict = {}
        self.connected = asyncio.Event()
        self._queue: asyncio.Queue = asyncio.Queue(maxsize=queue_size)
        self._conn: P.ClientConnection | None = None
        self._writer: asyncio.StreamWriter | None = None
        self._resets: list[dict] = []
        self._closing = False
        self._status_waiters: list[asyncio.Future] = []

    # -- public API --------------------------------------------------------
    async def frames(self) -> AsyncIterator[P.Frame]:
        """Frames as they arrive, across reconnections, until :meth:`close`."""
        runner = asyncio.ensure_future(self._run())
        try:
            while True:
                getter = asyncio.ensure_future(self._queue.get())
                done, _ = await asyncio.wait({getter, runner}, return_when=asyncio.FIRST_COMPLETED)
                if getter in done:
                    item = getter.result()
                    if item is None:
                        return
                    yield item
                else:
                    getter.cancel()
                    runner.result()  # re-raise what ended the connection for good
                    return
        finally:
            self._closing = True
            runner.cancel()
            try:
                await runner
            except (asyncio.CancelledError, Exception):  # noqa: BLE001 - shutting down
                pass

    def take_resets(self) -> list[dict]:
        """Reset (pose calibration) requests that arrived since the last call."""
        out, self._resets = self._resets, []
        return out

    async def send(self, msg: dict) -> None:
        if self._conn is None or self._writer is None:
            raise HanimError("not connected")
        self._conn.send(msg)
        self._flush()
        await self._writer.drain()

    async def request_reset(self) -> None:
        """Ask the server for a pose reset; it is relayed to every client (this one included)."""
        await self.send({"type": "reset"})

    async def request_status(self, timeout: float = 2.0) -> dict:
        fut: asyncio.Future = asyncio.get_running_loop().create_future()
        self._status_waiters.append(fut)
        await self.send({"type": "status"})
        return await asyncio.wait_for(fut, timeout)

    async def close(self) -> None:
        self._closing = True
        if self._conn is not None and self._writer is not None and not self._writer.is_closing():
            try:
                # Written, not drained: the transport sends it before the socket closes.
                self._conn.send({"type": "bye", "reason": "client closing"})
                self._flush()
                self._writer.close()
            except (OSError, RuntimeError, ConnectionError):
                pass
        if not self._queue.full():
            self._queue.put_nowait(None)

    # -- internals ------------------------------------------------------------
    def _flush(self) -> None:
        if self._conn is not None and self._writer is not None and not self._writer.is_closing():
            data = self._conn.data_to_send()
            if data:
                self._writer.write(data)

    def _datagram(self, data: bytes) -> None:
        frame = self.receiver.feed(data)
        if frame is None:
            return
        if self._queue.full():  # a slow consumer gets the newest frames
            try:
                self._queue.get_nowait()
                self.stats.queue_drops += 1
            except asyncio.QueueEmpty:
                pass
        self._queue.put_nowait(frame)

    async def _run(self) -> None:
        backoff = 0.5
        while not self._closing:
            try:
                await self._session()
                backoff = 0.5
            except AuthError:
                raise
            except (OSError, ConnectionError, ProtocolError, asyncio.TimeoutError, asyncio.IncompleteReadError) as exc:
                if not self.reconnect or self._closing:
                    raise HanimError(f"{self.host}:{self.port}: {exc}") from exc
                log.warning("connection to %s:%d: %s; retrying in %.1f s", self.host, self.port,
                            exc or exc.__class__.__name__, backoff)
            self.connected.clear()
            if self._closing or not self.reconnect:
                break
            self.stats.reconnects += 1
            await asyncio.sleep(backoff)
            backoff = min(backoff * 2, self.max_backoff)
        if not self._queue.full():
            self._queue.put_nowait(None)

    async def _session(self) -> None:
        loop = asyncio.get_running_loop()
        reader, writer = await asyncio.wait_for(asyncio.open_connection(self.host, self.port), 5.0)
        self._writer = writer
        conn = self._conn = P.ClientConnection(name=self.name, secret=self.secret)
        transport = mtransport = None
        keep = None
        try:
            while True:
                data = await asyncio.wait_for(reader.read(4096), 30.0)
                if not data:
                    raise ConnectionError("the server closed the connection")
                try:
                    events = conn.receive(data)
                except ProtocolError as exc:
                    if "secret" in str(exc) or "protocol" in str(exc):
                        raise AuthError(str(exc)) from exc
                    raise
                self._flush()
                for ev in events:
                    if ev.kind == "welcome":
                        self.welcome = ev.data
                        transport, _ = await loop.create_datagram_endpoint(
                            lambda: _Datagrams(self), remote_addr=(self.host, int(ev.data["udp_port"])))
                        offer = ev.data.get("multicast")
                        if self.multicast and isinstance(offer, dict):
                            local = writer.get_extra_info("sockname")
                            mtransport = await self._join_multicast(loop, str(offer.get("group")),
                                                                    int(offer.get("port", 0)), local[0])
                        elif self.multicast:
                            log.warning("the server offers no multicast; receiving by unicast only")
                        keep = asyncio.ensure_future(self._prove(transport, conn))
                    elif ev.kind == "ready":
                        self.stats.connects += 1
                        self.receiver.newest = None  # a (re)started server numbers frames anew
                        self.connected.set()
                        log.info("streaming from %s:%d (session %s)", self.host, self.port,
                                 self.welcome.get("session"))
                    elif ev.kind == "busy":
                        self.stats.busy += 1
                        raise ConnectionError(f"server busy: {ev.data.get('reason', '')}")
                    elif ev.kind == "error":
                        reason = str(ev.data.get("reason", ""))
                        if "authentication" in reason or "version" in reason:
                            raise AuthError(f"the server refused us: {reason}")
                        raise ConnectionError(f"server error: {reason}")
                    elif ev.kind == "bye":
                        raise ConnectionError(f"server said bye: {ev.data.get('reason', '')}")
                    elif ev.kind == "reset":
                        self._resets.append(ev.data)
                    elif ev.kind == "status":
                        for fut in self._status_waiters:
                            if not fut.done():
                                fut.set_result(ev.data)
                        self._status_waiters.clear()
                await writer.drain()
        finally:
            if keep is not None:
                keep.cancel()
            for t in (transport, mtransport):
                if t is not None:
                    t.close()
            writer.close()
            self._conn = None
            self._writer = None

    async def _prove(self, transport, conn: P.ClientConnection) -> None:
        """Send the cookie from our UDP socket: fast until streaming, then as a keepalive."""
        while True:
            if conn.cookie is not None:
                transport.sendto(P.encode_cookie(conn.cookie))
            await asyncio.sleep(1.0 if conn.state is P.State.STREAMING else 0.2)

    async def _join_multicast(self, loop, group: str, port: int, interface: str):
        """A second UDP socket, bound to the group's port and joined to the group the server offers,
        on the interface that leads to the server (the local address of the control link).

        Frames then arrive twice (unicast and multicast); the receiver drops
        the second copy as old.
        """
        import struct

        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind(("", port))
            mreq = struct.pack("4s4s", socket.inet_aton(group), socket.inet_aton(interface))
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreq)
        except OSError as exc:
            sock.close()
            log.warning("cannot join multicast group %s:%d: %s", group, port, exc)
            return None
        self.multicast_joined = True
        transport, _ = await loop.create_datagram_endpoint(lambda: _Datagrams(self), sock=sock)
        return transport
