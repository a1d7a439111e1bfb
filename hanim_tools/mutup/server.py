"""hanim-serve: the MUTUP server's asyncio layer, which only moves bytes and keeps timers.

Every decision is the core's (:class:`~.core.ServerCore`): this module reads sockets, calls the
core with the time, and does the actions it returns, always with a deadline. Clients: a TCP
control link each and a UDP data link proven by return routability (docs/protocol.md). Inputs
are :class:`~.sources.Source` objects (MARG sensors, SlimeVR trackers, a NATS edge, a replay):
each is given a :class:`Feed` and never holds the server. Listeners (a NATS publisher) hear every
frame and reset. Peer faults are counted and survived (docs/security.md).
"""

from __future__ import annotations

import asyncio
import logging
import socket
import time

from hanim_tools.errors import HanimError
from hanim_tools.mutup import events as E
from hanim_tools.mutup import protocol as P
from hanim_tools.mutup.actions import Action
from hanim_tools.mutup.core import (
    Assign,
    Close,
    ForwardReset,
    Notify,
    PerformerSpec,
    Refuse,
    SendControl,
    SendDatagram,
    SendFrames,
    ServerConfig,
    ServerCore,
    ServerStats,
)
from hanim_tools.mutup.dataplane import DataPlane
from hanim_tools.mutup.sources import MargSensors, Source
from hanim_tools.mutup.udp import udp_socket

__all__ = ["ServerConfig", "MutupServer", "ServerStats", "PerformerSpec", "Feed"]

log = logging.getLogger(__name__)


def _now_us() -> int:
    return time.time_ns() // 1000


class _DataPort(asyncio.DatagramProtocol):
    def __init__(self, server: MutupServer) -> None:
        self.server = server

    def datagram_received(self, data: bytes, addr) -> None:
        self.server._run(self.server.core.datagram(data, addr, time.monotonic()))

    def error_received(self, exc: Exception) -> None:
        log.debug("data socket error: %s", exc)


class Feed:
    """What a source may do to the server: hand it data and requests for its performers. Each call
    gives the core the time and does what it decides."""

    def __init__(self, server: MutupServer) -> None:
        self._server = server
        self._core = server.core

    @property
    def config(self) -> ServerConfig:
        return self._core.cfg

    @property
    def roster(self) -> E.Roster:
        return self._core.roster

    def layout(self) -> E.Layout:
        return self._core.layout()

    def performer_specs(self) -> list[PerformerSpec]:
        return self.config.performer_specs()

    def sensor_datagram(self, pid: int, port_index: int, data: bytes, addr: tuple) -> None:
        self._server._run(self._core.sensor_datagram(pid, port_index, data, addr, time.monotonic(), _now_us()))

    def sensor_datagrams(self, batch: list[tuple]) -> None:
        """Datagrams that arrived together, each (performer, port index, data, address): one call."""
        self._server._run(self._core.sensor_datagrams(batch, time.monotonic(), _now_us()))

    def orientations(self, pid: int, quats, status, counter: int) -> None:
        """Orientations fused elsewhere (trackers, an older recording): the performer's body solves them."""
        self._server._run(self._core.orientations(pid, quats, status, counter, time.monotonic(), _now_us()))

    def frames(self, pid: int, frames: list[bytes], *, renumber: bool = False) -> None:
        self._server._run(self._core.frames(pid, frames, time.monotonic(), renumber=renumber))

    def request_reset(self, pid: int, kind: str, by: str) -> None:
        log.info("%s reset asked for by %s", kind, by)
        self._server._run(self._core.request_reset(pid, kind, by, time.monotonic()))

    def take_reset(self, pid: int, kind: str, by: str) -> None:
        """A reset taken at once (a recording's, at its frame)."""
        self._server._run(self._core.take_reset(pid, kind, by, time.monotonic()))

    def relay_reset(self, pid: int, kind: str, by: str, behind: int = 0) -> None:
        self._server._run(self._core.relay_reset(pid, kind, by, behind))

    def relay_pending(self, pid: int, pending: E.ResetPending) -> None:
        self._server._run(self._core.relay_pending(pid, pending))

    def panel(self, rows: list[dict], push: bool = False) -> None:
        """The source's panel rows (its trackers): sent with the next panel, or at once (``push``)."""
        self._server._run(self._core.set_panel(rows, time.monotonic(), push))

    def upstream(self, state: str, reason: str = "") -> None:
        self._server._run(self._core.set_upstream(state, reason))

    def remote_reset(self, pid: int, kind: str, by: str) -> str:
        """A reset asked for from outside the clients (NATS): why the core refused it, or ''."""
        refused, actions = self._core.remote_reset(pid, kind, by, time.monotonic())
        self._server._run(actions)
        return refused

    def rejected(self, n: int = 1) -> None:
        """Datagrams a source refused (from an address outside the allowed sources)."""
        self._core.rejected(n)

    def listen(self, listener) -> None:
        """Hear every frame (``on_frames(frames, performer)``) and reset (``on_event(event, performer)``)."""
        if listener not in self._server.listeners:
            self._server.listeners.append(listener)

    def unlisten(self, listener) -> None:
        if listener in self._server.listeners:
            self._server.listeners.remove(listener)

    def latest(self, pid: int):
        return self._core.latest(pid, time.monotonic())


def _ranges(ports) -> str:
    """Port numbers as runs: 8000-8014,8020."""
    ports = sorted(set(ports))
    out, start = [], None
    for a, b in zip(ports, ports[1:] + [None]):
        start = a if start is None else start
        if b != a + 1:
            out.append(str(start) if start == a else f"{start}-{a}")
            start = None
    return ",".join(out)


class MutupServer:
    """The server: ``async with MutupServer(config, sources) as server: ...``, or ``await start()`` then
    ``await serve_forever()`` or ``close()``. Without ``sources``, a server with sensor ports
    (``layout`` other than 'none') reads MARG sensors (:class:`~.sources.MargSensors`)."""

    def __init__(self, config: ServerConfig, sources: list[Source] | tuple = ()) -> None:
        self.core = ServerCore(config)
        self.cfg = config
        self.sources: list[Source] = list(sources)
        if config.layout != "none" and not any(isinstance(s, MargSensors) for s in self.sources):
            self.sources.insert(0, MargSensors())
        self.feed = Feed(self)
        self.listeners: list = []  # on_frames(frames, performer), on_event(ResetNotice | ResetPending, performer)
        self._writers: dict[int, asyncio.StreamWriter] = {}
        self._tasks_by_session: dict[int, asyncio.Task] = {}
        self._transports: list[asyncio.BaseTransport] = []
        self._data_sock: socket.socket | None = None
        self._fanout: DataPlane | None = None
        self._tcp: asyncio.Server | None = None
        self._timer: asyncio.TimerHandle | None = None
        self._timer_when = float("inf")
        self._closed = asyncio.Event()
        self._started = False

    @property
    def stats(self) -> ServerStats:
        return self.core.stats

    @property
    def roster(self) -> E.Roster:
        return self.core.roster

    async def __aenter__(self) -> MutupServer:
        await self.start()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    # -- start and stop ----------------------------------------------------
    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        cfg = self.cfg
        # The data socket is made here so that the fan-out can call its sendto() directly,
        # without the transport's per-datagram bookkeeping.
        sock = self._data_sock = udp_socket(cfg.bind, cfg.port, socket.SO_SNDBUF, 4 << 20)
        try:
            t, _ = await loop.create_datagram_endpoint(lambda: _DataPort(self), sock=sock)
            self._transports.append(t)
            self.core.bound(sock.getsockname()[1])  # before the multicast group's port, which follows it
            group = (cfg.multicast, self.core.multicast_port) if cfg.multicast else None
            self._fanout = DataPlane(sock, group, cfg.data_plane, cfg.data_plane_process_at)
            if cfg.multicast:
                sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, cfg.multicast_ttl)
                sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
                if cfg.bind not in ("", "0.0.0.0"):
                    # Send the group's datagrams out of the interface the server is bound to.
                    sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(cfg.bind))
            if any(getattr(source, "decides_resets", False) for source in self.sources):
                self.core.resets_decided_upstream()
            for source in self.sources:
                await source.start(self.feed)
            self._tcp = await asyncio.start_server(self._handle, cfg.bind, cfg.port, limit=P.MAX_CONTROL * 4)
        except BaseException:
            await self.close()
            raise
        self._started = True
        self._arm()
        ports = [p for s in self.sources for p in getattr(s, "ports", [])]
        if ports:
            log.info("listening on %s:%d (TCP control, UDP data); sensors on UDP %s (%s layout), from %s",
                     cfg.bind, cfg.port, _ranges(ports), cfg.layout, ", ".join(sorted(self.core.sources)))
        else:  # a replay, an edge: no sensors ("sensors on UDP none none" said nothing)
            log.info("listening on %s:%d (TCP control, UDP data)", cfg.bind, cfg.port)
        if not self.roster.single:
            specs = {s.name: s for s in cfg.performer_specs()}
            log.info("performers: %s", ", ".join(n if cfg.layout == "none" else
                                                 f"{n} (sensors from UDP {specs[n].sensor_port})"
                                                 for n in self.roster.names))
        if not self.core.calibrated and cfg.layout != "none":
            log.warning("no calibration file: the sensors run on their converters' nominal scale, so "
                        "orientations may drift or be off (make one with hanim-calibrate, or hanim-sim "
                        "--calibration-out for simulated sensors)")

    @property
    def ports(self) -> tuple[int, int]:
        """(TCP control port, UDP data port) actually bound (useful with port 0)."""
        tcp = self._tcp.sockets[0].getsockname()[1] if self._tcp else 0
        return tcp, self.core.udp_port

    async def serve_forever(self) -> None:
        await self._closed.wait()

    async def close(self) -> None:
        if self._closed.is_set():
            return
        self._closed.set()
        self._run(self.core.shutdown())
        if self._tcp is not None:
            self._tcp.close()
        for source in self.sources:
            try:
                await source.close()
            except Exception as exc:  # noqa: BLE001 - one source's failure must not keep the others open
                log.warning("closing %s: %s", type(source).__name__, exc)
        if self._timer is not None:
            self._timer.cancel()
        if self._fanout is not None:
            self._fanout.close()  # what is queued goes out before the socket closes
        for t in self._transports:
            t.close()
        tasks = [t for t in self._tasks_by_session.values() if t is not asyncio.current_task()]
        for task in tasks:
            task.cancel()
        if tasks:
            await asyncio.wait(tasks, timeout=1.0)
        if self._tcp is not None:
            await self._tcp.wait_closed()
        await asyncio.sleep(0)  # a transport closes its socket on the loop's next turn: then the ports are free

    # -- what the core decided -------------------------------------------------------------------
    def _run(self, actions: list[Action]) -> None:
        """Do what the core decided, in order: the one place every action is dispatched."""
        for a in actions:
            match a:
                case SendFrames():
                    self._send_frames(a)
                case SendControl(session, data):
                    self._write(session, data)
                case Refuse(session, data):
                    self._write(session, data)
                    self._close_client(session)
                case Close(session):
                    self._close_client(session)
                case SendDatagram(addr, data):
                    try:
                        self._data_sock.sendto(data, addr)
                    except OSError:
                        self.core.sent(0, 1)
                case Notify(performer, event):
                    for listener in self.listeners:
                        listener.on_event(event, performer)
                case ForwardReset(performer, kind, by):
                    for source in self.sources:
                        if getattr(source, "decides_resets", False):
                            source.reset(performer, kind, by)
                case Assign():
                    self._assign(a)
                case _:
                    raise TypeError(f"the core returned {a!r}, which is no action")
        if self._fanout is not None:
            self.core.sent(*self._fanout.counts())
        if self._started and not self._closed.is_set():
            self._arm()

    def _send_frames(self, a: SendFrames) -> None:
        # The data plane sends them (dataplane.DataPlane: a thread, or a process of its own): nothing the
        # loop does holds them back.
        self._fanout.submit(a.frames, a.targets, a.performer)
        for listener in self.listeners:
            listener.on_frames(a.frames, a.performer)

    def _write(self, session: int, data: bytes) -> None:
        w = self._writers.get(session)
        if w is None or w.is_closing():
            return
        w.write(data)
        if w.transport.get_write_buffer_size() > self.cfg.max_write_buffer:
            self._run(self.core.slow(session, "not reading its control link"))

    def _close_client(self, session: int) -> None:
        w = self._writers.pop(session, None)
        if w is not None:
            try:
                w.close()
            except (OSError, RuntimeError):
                pass
        task = self._tasks_by_session.pop(session, None)
        if task is not None and task is not asyncio.current_task():
            task.cancel()

    def _assign(self, a: Assign) -> None:
        takers = [s for s in self.sources if hasattr(s, "assign")]
        if not takers:
            log.info("client %d asked to assign a tracker, but this server has no trackers", a.session)
            return
        try:
            for source in takers:
                source.assign(a.tracker, a.joint or None)
        except HanimError as exc:
            log.info("client %d: cannot assign %s: %s", a.session, a.tracker, exc)
            return
        log.info("client %d put tracker %s on %s", a.session, a.tracker, a.joint or "no joint")

    # -- timers ------------------------------------------------------------------------------------
    def _arm(self) -> None:
        """Arm the one timer at the core's next deadline, unless it is armed for earlier already
        (an early wake-up finds nothing due and re-arms)."""
        when = self.core.next_deadline()
        if self._timer is not None:
            if self._timer_when <= when:
                return
            self._timer.cancel()
        loop = asyncio.get_running_loop()
        self._timer_when = when
        self._timer = loop.call_at(loop.time() + max(0.0, when - time.monotonic()), self._on_timer)

    def _on_timer(self) -> None:
        self._timer = None
        self._timer_when = float("inf")
        if self._closed.is_set():
            return
        self._run(self.core.tick(time.monotonic(), _now_us()))

    # -- clients: TCP --------------------------------------------------------------------------
    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        peer = writer.get_extra_info("peername")
        core = self.core
        session, actions = core.accept(peer[0] if peer else "?", time.monotonic())
        self._writers[session] = writer
        self._tasks_by_session[session] = asyncio.current_task()
        self._run(actions)
        if not core.has(session):  # refused
            self._close_client(session)
            return
        try:
            while core.has(session):
                now = time.monotonic()
                try:
                    async with asyncio.timeout(max(0.01, core.deadline(session) - now)):
                        data = await reader.read(4096)
                except asyncio.TimeoutError:
                    data = None
                now = time.monotonic()
                if data is None:
                    self._run(core.expire(session, now))
                elif not data:
                    self._run(core.lost(session, "connection closed"))
                    break
                else:
                    self._run(core.receive(session, data, now))
                if not core.has(session):
                    break
                async with asyncio.timeout(self.cfg.write_timeout):
                    await writer.drain()
        except asyncio.TimeoutError:
            self._run(core.slow(session, "its control link did not drain in time"))
        except (ConnectionError, OSError) as exc:
            self._run(core.lost(session, f"connection lost ({exc.__class__.__name__})"))
        except asyncio.CancelledError:
            # Dropped from elsewhere, or shutting down: end quietly (asyncio's stream
            # server logs a cancelled handler as an error).
            pass
        finally:
            self._run(core.lost(session, "connection ended"))
            self._close_client(session)

    # -- for the command line and the tests -----------------------------------------------------
    def status(self) -> E.ServerStatus:
        if self._fanout is not None:
            self.core.sent(*self._fanout.counts())
        return self.core.status(time.monotonic())
