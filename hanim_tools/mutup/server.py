"""hanim-serve: the MUTUP server (asyncio layer around :mod:`.protocol`).

Sensors in: UDP datagrams of raw MARG data, in either layout of
docs/marg.md, accepted only from configured source addresses, decoded
(one decoder per port), calibrated and turned into orientations by one
:class:`~hanim_tools.marg.bank.SensorBank`.

The shared frame (the thesis's "shared array"): the latest orientation and
status of every sensor, encoded once per update and sent to every streaming
client. Samples that arrive within :attr:`ServerConfig.coalesce` of each
other (the 15 datagrams of one sample instant) make one frame.

Clients: a TCP control link each (challenge, hello with optional HMAC
authentication, welcome with a cookie) and a UDP data link, set up only
after the client proves it receives there: it sends the cookie from its UDP
socket and the server streams to that datagram's source address, never to
an address named in a message. Peer faults are counted and survived.
"""

from __future__ import annotations

import asyncio
import logging
import socket
import time
from dataclasses import dataclass, field

import numpy as np

from ..errors import ProtocolError
from ..marg.bank import SensorBank
from ..marg.calibration import Calibration
from ..marg.frames import Decoder
from ..skeleton import ANDY15
from . import protocol as P
from .fanout import Fanout

__all__ = ["ServerConfig", "MutupServer", "ServerStats"]

log = logging.getLogger(__name__)


@dataclass
class ServerConfig:
    bind: str = "127.0.0.1"
    port: int = 7000  # TCP control and UDP data
    sensor_port: int = 8000  # first sensor port (layout 'sensor': one per sensor)
    layout: str = "sensor"
    sensor_sources: tuple[str, ...] = ("127.0.0.1", "::1")
    sensor_bind: str = "0.0.0.0"
    calibration: Calibration | None = None
    estimator: str = "vqf"
    rate_hz: float = 100.0
    n_sensors: int = 15
    max_clients: int = 64
    per_address: int = 16
    handshake_timeout: float = 5.0
    secret: bytes | None = None
    stale_after: float = 0.2
    keepalive: float = 2.0
    client_timeout: float = 6.0
    status_interval: float = 5.0
    coalesce: float = 0.002
    heartbeat: float = 0.1
    multicast: str | None = None
    multicast_port: int = 0  # 0: the client port + 1
    multicast_ttl: int = 1


@dataclass
class ServerStats:
    samples: int = 0
    frames: int = 0
    datagrams_out: int = 0
    send_drops: int = 0
    rejected_sensor_datagrams: int = 0
    bad_data_datagrams: int = 0
    protocol_errors: int = 0
    busy: int = 0
    handshake_timeouts: int = 0
    clients_total: int = 0
    timed_out: int = 0
    decoders: dict[int, Decoder] = field(default_factory=dict)


class _Client:
    __slots__ = ("conn", "writer", "session", "addr", "peer", "last_udp", "task")

    def __init__(self, conn: P.ServerConnection, writer: asyncio.StreamWriter, session: int, peer: str) -> None:
        self.conn = conn
        self.writer = writer
        self.session = session
        self.addr: tuple | None = None
        self.peer = peer
        self.last_udp = 0.0
        self.task: asyncio.Task | None = None


class _DataPort(asyncio.DatagramProtocol):
    def __init__(self, server: MutupServer) -> None:
        self.server = server

    def datagram_received(self, data: bytes, addr) -> None:
        self.server._data_datagram(data, addr)

    def error_received(self, exc: Exception) -> None:
        log.debug("data socket error: %s", exc)


class MutupServer:
    """The server. ``await start()``, then ``await serve_forever()`` or ``close()``."""

    def __init__(self, config: ServerConfig) -> None:
        self.cfg = config
        n = config.n_sensors
        self.bank = SensorBank(config.calibration, config.rate_hz, estimator=config.estimator, n_sensors=n)
        self.quats = np.zeros((n, 4))
        self.quats[:, 0] = 1.0
        self.last_seen = np.full(n, -np.inf)
        self.saturated = np.zeros(n, dtype=bool)
        self.counter = 0
        self.seq = 0
        self._pending: list = []
        self._pending_time_us = 0
        self._pending_sensors: set[int] = set()
        self._active: set[int] = set(range(n))  # sensors heard from lately
        self._sensor_socks: list[socket.socket] = []
        self._target_cache: list | None = None
        self.stats = ServerStats()
        self.clients: dict[int, _Client] = {}
        self.by_cookie: dict[bytes, _Client] = {}
        self._sessions = 0
        self._flush_handle: asyncio.TimerHandle | None = None
        self._last_flush = 0.0
        self._transports: list[asyncio.BaseTransport] = []
        self._data_sock: socket.socket | None = None
        self._tcp: asyncio.Server | None = None
        self._tasks: list[asyncio.Task] = []
        self._sources = set(config.sensor_sources)
        self._closed = asyncio.Event()
        self._last_status = (time.monotonic(), 0, 0)

    # -- start and stop ----------------------------------------------------
    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        cfg = self.cfg
        ports = [cfg.sensor_port + k for k in range(cfg.n_sensors)] if cfg.layout == "sensor" else [cfg.sensor_port]
        for port in ports:
            # Sensor sockets are read straight from the selector, all queued datagrams per
            # wake-up: at 1,500 datagrams a second the transport layer's cost shows.
            sock = socket.socket(socket.AF_INET6 if ":" in cfg.sensor_bind else socket.AF_INET, socket.SOCK_DGRAM)
            try:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
                sock.bind((cfg.sensor_bind, port))
            except OSError:
                sock.close()
                raise
            sock.setblocking(False)
            decoder = Decoder()
            self.stats.decoders[port] = decoder
            loop.add_reader(sock.fileno(), self._sensor_readable, sock, decoder)
            self._sensor_socks.append(sock)
        # The data socket is made here so that the fan-out can call its sendto() directly,
        # without the transport's per-datagram bookkeeping.
        family = socket.AF_INET6 if ":" in cfg.bind else socket.AF_INET
        sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 << 20)
            sock.bind((cfg.bind, cfg.port))
        except OSError:
            sock.close()
            raise
        sock.setblocking(False)
        t, _ = await loop.create_datagram_endpoint(lambda: _DataPort(self), sock=sock)
        self._transports.append(t)
        self._data_sock = sock
        self._fanout = Fanout(sock)
        if cfg.multicast:
            self._data_sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, cfg.multicast_ttl)
            self._data_sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
            if cfg.bind not in ("", "0.0.0.0"):
                # Send the group's datagrams out of the interface the server is bound to.
                self._data_sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(cfg.bind))
        self._tcp = await asyncio.start_server(self._handle, cfg.bind, cfg.port, limit=P.MAX_CONTROL * 4)
        self._tasks.append(asyncio.ensure_future(self._housekeeping()))
        log.info("listening on %s:%d (TCP control, UDP data); sensors on UDP %s %s, from %s",
                 cfg.bind, cfg.port, ",".join(map(str, ports)), cfg.layout, ", ".join(sorted(self._sources)))

    @property
    def ports(self) -> tuple[int, int]:
        """(TCP control port, UDP data port) actually bound (useful with port 0)."""
        tcp = self._tcp.sockets[0].getsockname()[1] if self._tcp else 0
        udp = self._data_sock.getsockname()[1] if self._data_sock else 0
        return tcp, udp

    async def serve_forever(self) -> None:
        await self._closed.wait()

    async def close(self) -> None:
        for c in list(self.clients.values()):
            self._drop(c, "server shutting down", bye=True)
        if self._tcp is not None:
            self._tcp.close()
        loop = asyncio.get_running_loop()
        for sock in self._sensor_socks:
            loop.remove_reader(sock.fileno())
            sock.close()
        self._sensor_socks.clear()
        for t in self._transports:
            t.close()
        for task in self._tasks:
            task.cancel()
        if self._flush_handle is not None:
            self._flush_handle.cancel()
        self._closed.set()

    # -- sensors -----------------------------------------------------------
    def _sensor_readable(self, sock: socket.socket, decoder: Decoder) -> None:
        for _ in range(64):  # bounded, so one flooded port cannot starve the others
            try:
                data, addr = sock.recvfrom(4096)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:  # e.g. an ICMP error queued on the socket
                log.debug("sensor socket: %s", exc)
                return
            self._sensor_datagram(decoder, data, addr)

    def _sensor_datagram(self, decoder: Decoder, data: bytes, addr) -> None:
        if addr[0] not in self._sources:
            self.stats.rejected_sensor_datagrams += 1
            return
        samples = decoder.feed(data)
        if not samples:
            return
        n = self.cfg.n_sensors
        samples = [s for s in samples if s.sensor < n]
        if not samples:
            return
        if not self._pending:
            self._pending_time_us = time.time_ns() // 1000
            self._pending_sensors = set()
        self._pending.extend(samples)
        self._pending_sensors.update(s.sensor for s in samples)
        self.stats.samples += len(samples)
        if self._pending_sensors >= self._active:
            # Every sensor heard from lately has reported: no reason to wait any longer.
            if self._flush_handle is not None:
                self._flush_handle.cancel()
            self._flush()
        elif self._flush_handle is None:
            self._flush_handle = asyncio.get_running_loop().call_later(self.cfg.coalesce, self._flush)

    def _apply(self, samples: list, now: float) -> None:
        sensors = [s.sensor for s in samples]
        quats = self.bank.update(sensors, [s.counts for s in samples])
        self.quats[sensors] = quats
        self.last_seen[sensors] = now
        self.saturated[sensors] = [bool(s.status & 1) for s in samples]
        self.counter = samples[-1].counter

    def status_bits(self, now: float) -> np.ndarray:
        bits = np.zeros(self.cfg.n_sensors, dtype=np.uint8)
        bits[now - self.last_seen > self.cfg.stale_after] |= P.STATUS_STALE
        bits[~np.isfinite(self.last_seen)] |= P.STATUS_NOT_SEEN
        bits[self.saturated] |= P.STATUS_SATURATED
        return bits

    def _flush(self) -> None:
        """Turn the pending samples into frames: one per sample instant (sample counter).

        Adapters may deliver several samples of a sensor in one datagram (two in
        the thesis's setup), so a batch can span instants; each instant gets its
        own frame, in order, so clients still see the sensor rate.
        """
        self._flush_handle = None
        now = time.monotonic()
        pending, self._pending = self._pending, []
        if not pending:
            self._send_frame(now, time.time_ns() // 1000)
            return
        first = pending[0].counter
        groups: dict[int, list] = {}
        for smp in pending:
            groups.setdefault((smp.counter - first) & 0xFFFF, []).append(smp)
        for key in sorted(groups):
            self._apply(groups[key], now)
            self._send_frame(now, self._pending_time_us)
        self._active = set(np.flatnonzero(now - self.last_seen <= self.cfg.stale_after).tolist())

    def _send_frame(self, now: float, timestamp_us: int) -> None:
        """Encode the shared frame once and send it to every streaming client."""
        self._last_flush = now
        frame = P.encode_frame(self.seq, self.counter, timestamp_us, self.quats, self.status_bits(now))
        self.seq = (self.seq + 1) & 0xFFFFFFFF
        self.stats.frames += 1
        sock = self._data_sock
        if sock is None:
            return
        sent, drops = self._fanout.send(frame, self._targets())
        if self.cfg.multicast:
            try:
                sock.sendto(frame, (self.cfg.multicast, self._multicast_port()))
                sent += 1
            except OSError:
                drops += 1
        self.stats.datagrams_out += sent
        self.stats.send_drops += drops

    def _targets(self) -> list:
        """The streaming clients' data addresses, rebuilt only when a client comes, goes or moves."""
        if self._target_cache is None:
            self._target_cache = [c.addr for c in self.clients.values() if c.addr is not None]
        return self._target_cache

    # -- clients: UDP ----------------------------------------------------------
    def _data_datagram(self, data: bytes, addr) -> None:
        cookie = P.decode_cookie(data)
        client = self.by_cookie.get(cookie) if cookie is not None else None
        if client is None:
            self.stats.bad_data_datagrams += 1
            return
        client.last_udp = time.monotonic()
        client.conn.last_heard = client.last_udp
        if client.addr != addr:
            # The cookie proves the sender receives at this address (also after a NAT rebinding).
            client.addr = addr
            self._target_cache = None
        if client.conn.state is P.State.WELCOMED:
            client.conn.proved()
            self._write(client)
            log.info("client %d (%s, %s) streaming to %s:%d", client.session, client.conn.name, client.peer,
                     addr[0], addr[1])

    # -- clients: TCP ------------------------------------------------------------
    def _write(self, client: _Client) -> None:
        data = client.conn.data_to_send()
        if data and not client.writer.is_closing():
            client.writer.write(data)

    def _drop(self, client: _Client, reason: str, *, bye: bool = False, error: bool = False) -> None:
        if self.clients.pop(client.session, None) is None:
            return
        self._target_cache = None
        self.by_cookie.pop(client.conn.cookie, None)
        if not client.writer.is_closing():
            try:
                if bye or error:
                    client.conn.send({"type": "error" if error else "bye", "reason": reason})
                    self._write(client)
                client.writer.close()
            except (OSError, RuntimeError):
                pass
        client.conn.close()
        log.info("client %d (%s) left: %s", client.session, client.peer, reason)

    async def _reject(self, writer: asyncio.StreamWriter, kind: str, reason: str) -> None:
        try:
            writer.write(P.encode_control({"type": kind, "reason": reason}))
            await asyncio.wait_for(writer.drain(), 1.0)
        except (OSError, asyncio.TimeoutError, ConnectionError):
            pass
        finally:
            writer.close()

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        peer = writer.get_extra_info("peername")
        ip = peer[0] if peer else "?"
        cfg = self.cfg
        if len(self.clients) >= cfg.max_clients:
            self.stats.busy += 1
            await self._reject(writer, "busy", f"the server is full ({cfg.max_clients} clients)")
            return
        if sum(1 for c in self.clients.values() if c.peer == ip) >= cfg.per_address:
            self.stats.busy += 1
            await self._reject(writer, "busy", f"too many connections from {ip} (limit {cfg.per_address})")
            return
        now = time.monotonic()
        conn = P.ServerConnection(secret=cfg.secret, now=now)
        self._sessions += 1
        client = _Client(conn, writer, self._sessions, ip)
        self.clients[client.session] = client
        self.by_cookie[conn.cookie] = client
        self.stats.clients_total += 1
        self._write(client)
        try:
            while client.session in self.clients:
                timeout = cfg.keepalive
                if conn.state is not P.State.STREAMING:
                    timeout = max(0.05, conn.created + cfg.handshake_timeout - time.monotonic())
                try:
                    data = await asyncio.wait_for(reader.read(4096), timeout)
                except asyncio.TimeoutError:
                    now = time.monotonic()
                    if conn.state is not P.State.STREAMING and now - conn.created >= cfg.handshake_timeout:
                        self.stats.handshake_timeouts += 1
                        self._drop(client, "handshake timeout", error=True)
                        break
                    if now - conn.last_heard > cfg.client_timeout:
                        self.stats.timed_out += 1
                        self._drop(client, "client stopped answering")
                        break
                    conn.send({"type": "ping", "t": now})
                    self._write(client)
                    continue
                if not data:
                    self._drop(client, "connection closed")
                    break
                try:
                    events = conn.receive(data, time.monotonic())
                except ProtocolError as exc:
                    self.stats.protocol_errors += 1
                    self._drop(client, str(exc), error=True)
                    break
                for ev in events:
                    self._event(client, ev)
                self._write(client)
                await writer.drain()
        except (ConnectionError, OSError) as exc:
            self._drop(client, f"connection lost ({exc.__class__.__name__})")
        except asyncio.CancelledError:
            # Shutting down: say bye and end quietly (asyncio's stream server logs a
            # cancelled handler as an error).
            self._drop(client, "server shutting down", bye=True)
        finally:
            if client.session in self.clients:
                self._drop(client, "connection ended")

    def _multicast_port(self) -> int:
        return self.cfg.multicast_port or self.ports[1] + 1

    def layout(self) -> dict:
        n = self.cfg.n_sensors
        out = {"sensors": n, "joints": list(range(n)), "names": [s.joint for s in ANDY15][:n],
               "rate": self.cfg.rate_hz, "estimator": self.cfg.estimator}
        if self.cfg.multicast:
            out["multicast"] = {"group": self.cfg.multicast, "port": self._multicast_port()}
        return out

    def _event(self, client: _Client, ev: P.Event) -> None:
        if ev.kind == "hello":
            client.conn.welcome(client.session, self.ports[1], self.layout())
            log.info("client %d (%s, %s) joined", client.session, ev.data["name"], client.peer)
        elif ev.kind == "status":
            client.conn.send({"type": "status", **self.status()})
        elif ev.kind == "reset":
            msg = {"type": "reset", "seq": self.seq, "by": client.conn.name}
            for c in self.clients.values():
                if c.conn.state in (P.State.WELCOMED, P.State.STREAMING):
                    c.conn.send(msg)
                    if c is not client:
                        self._write(c)
            log.info("pose reset requested by client %d (%s)", client.session, client.conn.name)
        elif ev.kind == "bye":
            self._drop(client, "said bye")

    # -- status --------------------------------------------------------------------
    def status(self) -> dict:
        now = time.monotonic()
        t0, s0, f0 = self._last_status
        dt = max(now - t0, 1e-9)
        dec = self.stats.decoders.values()
        stale = [int(k) for k in np.flatnonzero(self.status_bits(now) & (P.STATUS_STALE | P.STATUS_NOT_SEEN))]
        return {
            "clients": sum(1 for c in self.clients.values() if c.conn.state is P.State.STREAMING),
            "connections": len(self.clients),
            "samples_per_s": round((self.stats.samples - s0) / dt, 1),
            "frames_per_s": round((self.stats.frames - f0) / dt, 1),
            "samples": self.stats.samples, "frames": self.stats.frames,
            "lost_samples": sum(d.stats.lost for d in dec), "crc_errors": sum(d.stats.crc_errors for d in dec),
            "bytes_skipped": sum(d.stats.bytes_skipped for d in dec),
            "rejected_sensor_datagrams": self.stats.rejected_sensor_datagrams,
            "bad_data_datagrams": self.stats.bad_data_datagrams, "protocol_errors": self.stats.protocol_errors,
            "send_drops": self.stats.send_drops, "busy": self.stats.busy, "stale": stale,
        }

    async def _housekeeping(self) -> None:
        """Heartbeat frames while sensors are silent (so clients see them go stale), status lines."""
        next_status = time.monotonic() + self.cfg.status_interval
        while True:
            await asyncio.sleep(self.cfg.heartbeat)
            now = time.monotonic()
            if now - self._last_flush >= self.cfg.heartbeat and self._flush_handle is None:
                self._flush()
            if now >= next_status:
                st = self.status()
                log.info("clients %d | in %.0f samples/s | out %.0f frames/s | lost %d, crc %d, rejected %d, "
                         "send drops %d | stale %s", st["clients"], st["samples_per_s"], st["frames_per_s"],
                         st["lost_samples"], st["crc_errors"], st["rejected_sensor_datagrams"], st["send_drops"],
                         ",".join(map(str, st["stale"])) or "none")
                self._last_status = (now, self.stats.samples, self.stats.frames)
                next_status = now + self.cfg.status_interval
