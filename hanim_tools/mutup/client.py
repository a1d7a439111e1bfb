"""The MUTUP client (asyncio layer around :mod:`.protocol`).

:class:`MutupClient` connects over TCP, answers the challenge, and proves
its UDP address: it probes from its own UDP socket, the server answers that
address with a token, and the client returns the token over TCP (again
every second as a keepalive, and whenever a NAT rebinding moves it). It
yields the frames it receives, decoded for the skeleton the server's
welcome names. When the server goes away it reconnects with backoff (reset
after every session that streamed) and resumes; frames older than the newest
seen are dropped and gaps counted (:class:`~.datagrams.FrameReceiver`).
"""

from __future__ import annotations

import asyncio
import logging
import random
import socket
import struct
from dataclasses import dataclass
from typing import AsyncIterator, Protocol, runtime_checkable

from hanim_tools.errors import HanimError, ProtocolError, RefusedError
from hanim_tools.mutup import datagrams as D
from hanim_tools.mutup import events as E
from hanim_tools.mutup import protocol as P
from hanim_tools.mutup.udp import drain

__all__ = ["MutupClient", "ClientStats"]

log = logging.getLogger(__name__)

_RETRYABLE = (OSError, ConnectionError, asyncio.TimeoutError, asyncio.IncompleteReadError)


@dataclass
class ClientStats:
    connects: int = 0
    reconnects: int = 0
    busy: int = 0
    queue_drops: int = 0
    tokens: int = 0


class _Datagrams(asyncio.DatagramProtocol):
    def __init__(self, client: MutupClient) -> None:
        self.client = client

    def datagram_received(self, data: bytes, addr) -> None:
        self.client._datagram(data)

    def error_received(self, exc: Exception) -> None:
        log.debug("UDP error: %s", exc)


class _Batched:
    """A recorder's data socket, drained a batch at a time (every ``every`` seconds) rather than woken
    for each datagram: what a recorder needs, which keeps each datagram as the server sent it (its
    header's timestamp is the server's) and has no one to show a frame to. Its ``sendto`` and
    ``close`` are those the probe and the session's end use of a datagram transport."""

    def __init__(self, client: MutupClient, sock: socket.socket, every: float) -> None:
        self.client = client
        self.sock = sock
        self.task = asyncio.ensure_future(self._drain(every))

    @classmethod
    def open(cls, client: MutupClient, peer: tuple, port: int, every: float) -> _Batched:
        """A socket connected to the server's data port, at the address of the control link's peer."""
        family = socket.AF_INET6 if ":" in peer[0] else socket.AF_INET
        sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            sock.setblocking(False)
            sock.connect((peer[0], port, *peer[2:]))
        except OSError:
            sock.close()
            raise
        return cls(client, sock, every)

    async def _drain(self, every: float) -> None:
        take = self.client._datagram
        while True:
            await asyncio.sleep(every)
            drain(self.sock, lambda data, _addr: take(data), size=65536)

    def sendto(self, data: bytes) -> None:
        try:
            self.sock.send(data)
        except OSError as exc:
            log.debug("UDP error: %s", exc)

    def close(self) -> None:
        self.task.cancel()
        self.sock.close()


@runtime_checkable
class FrameSource(Protocol):
    """What every client of a server's frames is, over MUTUP (:class:`MutupClient`) or straight from NATS
    (:class:`~hanim_tools.adapters.nats_edge.NatsClient`): what :func:`hanim_tools.stream.stream` and
    :func:`~hanim_tools.stream.run` use, and the page's and the adapters' sinks read."""

    layout: E.Layout | None  # the welcome's (or the origin's) layout, once known
    receiver: D.FrameReceiver  # its counters: frames, gaps, bad datagrams
    connected: asyncio.Event  # set while frames can arrive
    panel: E.SensorPanel | None  # the latest sensor (tracker) panel
    upstream: E.Upstream  # the state of the server's own source
    last_refusal: str  # why it was last turned away ('' when it was not)
    performers: list[str] | None  # the performers it follows (None: all)
    multicast_joined: bool

    @property
    def where(self) -> str:
        """What it reads from, for people: HOST:PORT, or the NATS servers."""

    def frames(self) -> AsyncIterator[D.Frame]:
        """The frames as they arrive, until :meth:`close`."""

    def take_resets(self) -> list[E.ResetNotice]:
        """The reset notices since the last call."""

    def take_pending(self) -> list[E.ResetPending]:
        """The countdowns since the last call."""

    async def request_reset(self, kind: str = "full", performer: str = "") -> None:
        """Ask for a reset (the server's countdown decides)."""

    async def request_assign(self, tracker: str, joint: str) -> None:
        """Ask for a tracker to go on a joint (empty: off)."""

    async def close(self) -> None:
        """Stop and release what it opened."""


class MutupClient(FrameSource):
    """Frames from a hanim-serve; ``async for frame in client.frames(): ...``.

    ``reconnect``: keep trying (backoff 0.25 s doubling to ``max_backoff``,
    back to the start after every session that streamed) when the server is
    unreachable, busy or goes away. A refusal that retrying cannot fix (wrong
    secret, protocol version) and a server that breaks the protocol end it
    with a :class:`~hanim_tools.errors.HanimError`.
    """

    def __init__(self, host: str, port: int = 7000, *, name: str = "hanim-stream", secret: bytes | None = None,
                 reconnect: bool = True, max_backoff: float = 1.0, queue_size: int = 256,
                 multicast: bool = False, performers: list[str] | None = None) -> None:
        self.host = host
        self.port = port
        self.name = name
        self.secret = secret
        self.reconnect = reconnect
        self.max_backoff = max_backoff
        self.multicast = multicast
        self.performers = list(performers) if performers else None  # follow these (None: all)
        self.multicast_joined = False
        self.receiver = D.FrameReceiver()
        self.stats = ClientStats()
        self.layout: E.Layout | None = None
        self.session: int | None = None
        self.connected = asyncio.Event()
        self.last_refusal = ""  # why the server last turned this client away (the page says it)
        self._queue: asyncio.Queue = asyncio.Queue(maxsize=queue_size)
        self._conn: P.ClientConnection | None = None
        self._writer: asyncio.StreamWriter | None = None
        self._resets: list[E.ResetNotice] = []
        self._pending: list[E.ResetPending] = []
        self.panel: E.SensorPanel | None = None  # the server's latest sensor (tracker) panel
        self.upstream = E.Upstream("connected")  # the server's own source (an edge's NATS), as it says
        self._closing = False
        self._streamed = False  # a session reached streaming (a name that stops resolving later is retried)
        # Set, the frames' datagrams go to it as they arrive (data, timestamp µs), undecoded, and frames()
        # yields none: what a recorder needs, at a fraction of the cost.
        self.on_raw = None
        self.raw_batch = 0.1  # seconds between the reads of a recorder's data socket (see _Batched)
        self._status_waiters: list[asyncio.Future] = []

    def __repr__(self) -> str:
        return f"<MutupClient {self.host}:{self.port}>"

    @property
    def where(self) -> str:
        return f"{self.host}:{self.port}"

    # -- public API --------------------------------------------------------
    async def frames(self) -> AsyncIterator[D.Frame]:
        """Frames as they arrive, across reconnections, until :meth:`close`."""
        runner = asyncio.ensure_future(self._run())
        runner.add_done_callback(lambda _: self._end_queue())
        try:
            while True:
                # One await per frame, no task or future of its own: at 100 frames a second the
                # per-frame cost of the event loop is most of what a client spends.
                item = await self._queue.get()
                if item is None:
                    if runner.done() and not runner.cancelled():
                        runner.result()  # re-raise what ended the connection for good
                    return
                yield item
        finally:
            self._closing = True
            runner.cancel()
            try:
                await runner
            except asyncio.CancelledError:
                if asyncio.current_task().cancelling():
                    raise
            except Exception:  # noqa: BLE001 - shutting down
                pass

    def _end_queue(self) -> None:
        """The end marker, always delivered: the oldest frame makes room for it."""
        if self._queue.full():
            try:
                self._queue.get_nowait()
            except asyncio.QueueEmpty:
                pass
        self._queue.put_nowait(None)

    async def request_assign(self, tracker: str, joint: str) -> None:
        """Ask the server to put a tracker ("MAC/sensor") on a joint ("" takes it off)."""
        await self._send(lambda c: c.request_assign(tracker, joint))

    def take_pending(self) -> list[E.ResetPending]:
        """Reset countdown notices (a reset asked for, waiting, cancelled) since the last call."""
        out, self._pending = self._pending, []
        return out

    def take_resets(self) -> list[E.ResetNotice]:
        """Reset (pose calibration) notices that arrived since the last call."""
        out, self._resets = self._resets, []
        return out

    async def request_reset(self, kind: str = "full", performer: str = "") -> None:
        """Ask the server for a reset (of one performer, or of all this client follows); it is relayed to
        every client of that performer (this one included)."""
        await self._send(lambda c: c.request_reset(kind, performer))

    async def request_status(self, timeout: float = 2.0) -> E.ServerStatus:
        fut: asyncio.Future = asyncio.get_running_loop().create_future()
        self._status_waiters.append(fut)
        await self._send(lambda c: c.request_status())
        async with asyncio.timeout(timeout):
            return await fut

    async def close(self) -> None:
        self._closing = True
        if self._conn is not None and self._writer is not None and not self._writer.is_closing():
            try:
                # Written, not drained: the transport sends it before the socket closes.
                self._conn.bye()
                self._flush()
                self._writer.close()
            except (OSError, RuntimeError, ConnectionError):
                pass
        if not self._queue.full():
            self._queue.put_nowait(None)

    # -- internals ------------------------------------------------------------
    async def _send(self, action) -> None:
        if self._conn is None or self._writer is None:
            raise HanimError("not connected")
        action(self._conn)
        self._flush()
        async with asyncio.timeout(5.0):
            await self._writer.drain()

    def _flush(self) -> None:
        if self._conn is not None and self._writer is not None and not self._writer.is_closing():
            data = self._conn.data_to_send()
            if data:
                self._writer.write(data)

    def _datagram(self, data: bytes) -> None:
        conn = self._conn
        if conn is not None and data[:4] == D.TOKEN_MAGIC:
            if conn.token(data):
                self.stats.tokens += 1
                self._flush()
            return
        if self.on_raw is not None:  # a recorder: the datagram as it came, no decoding, no queue
            got = self.receiver.note(data)
            if got is not None:
                self.on_raw(data, got[2])
            return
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
        backoff = 0.25
        refused = 0
        where = f"{self.host}:{self.port}"
        while not self._closing:
            try:
                await self._session()
            except RefusedError as exc:
                if exc.fatal or not self.reconnect:
                    raise HanimError(f"{where}: {exc}") from exc
                self.last_refusal = str(exc)
                log.warning("%s: %s; retrying in about %.2f s", where, exc, backoff)
            except socket.gaierror as exc:  # a name that does not resolve: an error, unless it streamed before
                if not self._streamed or not self.reconnect:
                    raise HanimError(f"{where}: cannot find the host {self.host!r} ({exc.strerror or exc})") from exc
                log.warning("connection to %s: %s; retrying", where, exc.strerror or exc)
            except ProtocolError as exc:  # a server that breaks the protocol: retrying will not help
                if exc.code in ("auth", "version"):
                    raise HanimError(f"{where}: {exc}") from exc
                raise HanimError(f"{where}: not a hanim-serve this client can talk to: {exc}") from exc
            except ConnectionRefusedError as exc:
                if not self.reconnect or self._closing:
                    raise HanimError(f"{where}: nothing listens there ({exc.strerror or exc}): is hanim-serve "
                                     "running at that address?") from exc
                refused += 1
                # said once, then every half minute: the same line each second told nothing new
                (log.warning if refused % 30 == 1 else log.debug)(
                    "nothing listens at %s (is hanim-serve running there? start it, or give --server HOST:PORT "
                    "of one); retrying every %g s", where, self.max_backoff)
            except _RETRYABLE as exc:
                if not self.reconnect or self._closing:
                    raise HanimError(f"{where}: {exc or exc.__class__.__name__}") from exc
                log.warning("connection to %s: %s; retrying", where, exc or exc.__class__.__name__)
            if self.connected.is_set():
                backoff = 0.25  # a session that streamed was a good one: start the backoff over
                refused = 0
            self.connected.clear()
            if self._closing or not self.reconnect:
                break
            self.stats.reconnects += 1
            # jittered, and doubling for a busy server too: a crowd turned away together (a restarted or busy
            # server) must not come back together, and a crowd of 1,000 that came back every 0.2 s made the
            # server spend itself on refusals while the handshakes it had let in starved (918 of 1,000 in
            # after 30 s on a slow machine)
            await asyncio.sleep(backoff * (0.5 + random.random()))
            backoff = min(backoff * 2, self.max_backoff)
        if not self._queue.full():
            self._queue.put_nowait(None)

    async def _session(self) -> None:
        """One connection, until it fails: it always ends by an exception."""
        loop = asyncio.get_running_loop()
        async with asyncio.timeout(5.0):
            reader, writer = await asyncio.open_connection(self.host, self.port)
        self._writer = writer
        conn = self._conn = P.ClientConnection(name=self.name, secret=self.secret, performers=self.performers)
        transport = mtransport = None
        keep = None
        try:
            while True:
                async with asyncio.timeout(30.0):
                    data = await reader.read(4096)
                if not data:
                    raise ConnectionError("the server closed the connection")
                events = conn.receive(data)
                self._flush()
                for ev in events:
                    if isinstance(ev, E.Welcome):
                        self.layout, self.session = ev.layout, ev.session
                        if self.receiver.n != ev.layout.sensors:
                            self.receiver = D.FrameReceiver(ev.layout.sensors)
                        if self.on_raw is not None:  # a recorder: a batch of datagrams per wake-up
                            transport = _Batched.open(self, writer.get_extra_info("peername"), ev.udp_port,
                                                      self.raw_batch)
                        else:
                            transport, _ = await loop.create_datagram_endpoint(
                                lambda: _Datagrams(self), remote_addr=(self.host, ev.udp_port))
                        offer = ev.layout.multicast
                        if self.multicast and offer:
                            local = writer.get_extra_info("sockname")
                            mtransport = await self._join_multicast(loop, offer["group"], offer["port"], local[0])
                        elif self.multicast:
                            log.warning("the server offers no multicast; receiving by unicast only")
                        keep = asyncio.ensure_future(self._probe(transport, conn))
                    elif isinstance(ev, E.Ready):
                        self.stats.connects += 1
                        self.receiver.forget()  # a (re)started server numbers frames anew
                        self.connected.set()
                        self.last_refusal = ""
                        self._streamed = True
                        log.info("streaming from %s:%d (session %s)", self.host, self.port, self.session)
                    elif isinstance(ev, E.Refused):
                        if ev.code == "busy":
                            self.stats.busy += 1
                        raise RefusedError(ev.code, ev.reason)
                    elif isinstance(ev, E.ServerBye):
                        raise ConnectionError(f"server said bye: {ev.reason}")
                    elif isinstance(ev, E.ResetNotice):
                        self._resets.append(ev)
                    elif isinstance(ev, E.SensorPanel):
                        self.panel = ev
                    elif isinstance(ev, E.ResetPending):
                        self._pending.append(ev)
                        del self._pending[:-16]  # a client that never looks keeps only the latest
                    elif isinstance(ev, E.Upstream):
                        self.upstream = ev
                    elif isinstance(ev, E.StatusReport):
                        for fut in self._status_waiters:
                            if not fut.done():
                                fut.set_result(ev.status)
                        self._status_waiters.clear()
                async with asyncio.timeout(5.0):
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

    async def _probe(self, transport, conn: P.ClientConnection) -> None:
        """Probe from our UDP socket: often until streaming, then once a second as a keepalive."""
        probe = conn.probe_datagram()
        while True:
            transport.sendto(probe)
            await asyncio.sleep(1.0 if conn.state is P.State.STREAMING else 0.1)

    async def _join_multicast(self, loop, group: str, port: int, interface: str):
        """A second UDP socket, bound to the group's port and joined to the group the server offers,
        on the interface that leads to the server (the local address of the control link).

        Frames then arrive twice (unicast and multicast); the receiver drops
        the second copy as old.
        """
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
