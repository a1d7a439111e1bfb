"""hanim-serve: the MUTUP server, an asyncio layer that only moves bytes.

Sensors in: UDP datagrams of raw MARG data, in either layout of
docs/marg.md, accepted only from configured source addresses and decoded
(one decoder per port); the :class:`~.hub.Hub` calibrates, estimates and
turns them into frames. Clients: a TCP control link each, driven by a
:class:`~.protocol.ServerConnection`, and a UDP data link proven by
return routability (the client probes, the server answers that address with
a token, the client returns the token over TCP; docs/protocol.md).

Every decision lives in the sans-I/O parts; this module reads sockets,
calls them with the time, and writes what they return, always with a
deadline. Peer faults are counted and survived (docs/security.md).
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import socket
import time
from dataclasses import dataclass

from hanim_tools.errors import HanimError
from hanim_tools.marg.calibration import Calibration
from hanim_tools.skeleton import ANDY15_NAMES, ANDY15_PARENTS
from hanim_tools.mutup import datagrams as D
from hanim_tools.mutup import events as E
from hanim_tools.mutup import protocol as P
from hanim_tools.mutup.fanout import Fanout
from hanim_tools.mutup.links import ControlLinks, SourceFilter, _Client, _udp_socket
from hanim_tools.mutup.suit import Suit

__all__ = ["ServerConfig", "MutupServer", "ServerStats"]

log = logging.getLogger(__name__)


@dataclass
class ServerConfig:
    bind: str = "127.0.0.1"
    port: int = 7000  # TCP control and UDP data
    sensor_port: int = 8000  # first sensor port (layout 'sensor': one per sensor)
    layout: str = "sensor"  # 'sensor'/'compact' (a port per sensor), 'frame' (one port), 'none' (via publish())
    sensor_sources: tuple[str, ...] = ("127.0.0.1", "::1")
    sensor_bind: str = "0.0.0.0"
    calibration: Calibration | None = None
    estimator: str = "vqf"
    rate_hz: float = 100.0
    names: tuple[str, ...] = ANDY15_NAMES  # the skeleton the sensors drive: sensor k -> joint k
    parents: tuple[int, ...] = ANDY15_PARENTS
    max_clients: int = 64  # logged-in clients
    per_address: int = 16  # logged-in clients per address
    max_pending: int = 64  # connections before login (their own pool)
    pending_per_address: int = 4
    login_timeout: float = 2.0  # challenge to hello
    handshake_timeout: float = 5.0  # challenge to streaming
    write_timeout: float = 2.0  # every write to a client must drain within this
    max_write_buffer: int = 256 * 1024  # bytes queued to a client that does not read
    reset_interval: float = 0.5  # at most one reset per client per this interval
    reset_delay: float = 3.0  # a requested reset is taken this long after (a countdown for the wearer)
    reset_when_still: bool = False  # ... and only once every live sensor keeps still
    reset_still_timeout: float = 10.0  # give the reset up when the body does not keep still this long
    calibrated: bool | None = None  # what the welcome says of the sensors' calibration (None: the bank's)
    panel_interval: float = 1.0  # seconds between sensor panel messages to clients
    # Several performers: (name, first sensor port, calibration or None for the one above) each; empty: one
    # performer, "default", on sensor_port.
    performers: tuple = ()
    secret: bytes | None = None
    stale_after: float = 0.2
    keepalive: float = 2.0
    client_timeout: float = 6.0
    status_interval: float = 5.0
    coalesce: float = 0.002
    heartbeat: float = 0.1
    token_rate: float = 1000.0  # token datagrams per second, all sessions together
    multicast: str | None = None
    multicast_port: int = 0  # 0: the client port + 1
    multicast_ttl: int = 1

    @property
    def n_sensors(self) -> int:
        return len(self.names)


@dataclass
class ServerStats:
    datagrams_out: int = 0
    send_drops: int = 0
    rejected_sensor_datagrams: int = 0
    bad_data_datagrams: int = 0
    protocol_errors: int = 0
    busy: int = 0
    pending_evicted: int = 0
    handshake_timeouts: int = 0
    clients_total: int = 0
    timed_out: int = 0
    slow_dropped: int = 0
    tokens_sent: int = 0
    tokens_limited: int = 0
    resets: int = 0
    resets_limited: int = 0
    assigns_limited: int = 0


class _DataPort(asyncio.DatagramProtocol):
    def __init__(self, server: MutupServer) -> None:
        self.server = server

    def datagram_received(self, data: bytes, addr) -> None:
        self.server._data_datagram(data, addr)

    def error_received(self, exc: Exception) -> None:
        log.debug("data socket error: %s", exc)


class MutupServer(ControlLinks):
    """The server. ``await start()``, then ``await serve_forever()`` or ``close()``."""

    def __init__(self, config: ServerConfig) -> None:
        self.cfg = c = config
        if len(c.parents) != len(c.names):
            raise ValueError("the skeleton needs one parent per joint")
        specs = c.performers or (("default", c.sensor_port, None),)
        names = [spec[0] for spec in specs]
        if len(set(names)) != len(names) or not all(E.PERFORMER_NAME.match(n) for n in names) \
                or not 1 <= len(names) <= E.MAX_PERFORMERS:
            raise HanimError(f"performers need distinct names of letters, digits, '-' and '_' (at most "
                             f"{E.MAX_PERFORMERS}), got {names}")
        self.suits = [Suit(self, k, name, sensor_port=port, layout=c.layout,
                           calibration=cal if cal is not None else c.calibration)
                      for k, (name, port, *rest) in enumerate(specs) for cal in [rest[0] if rest else None]]
        self.timeouts = P.Timeouts(login=c.login_timeout, handshake=c.handshake_timeout, keepalive=c.keepalive,
                                   client=c.client_timeout)
        self.stats = ServerStats()
        self.clients: dict[int, _Client] = {}  # every control link, by session; logged in or not
        self._pending_by_ip: dict[str, int] = {}
        self._sessions = 0
        self._target_cache: dict[int, list] = {}
        # Who else hears every frame and event (a NATS publisher): on_frames(frames, pid), on_event(dict, pid).
        self.listeners: list = []
        self.upstream: dict = {"upstream": "connected", "reason": ""}
        self._transports: list[asyncio.BaseTransport] = []
        self._data_sock: socket.socket | None = None
        self._tcp: asyncio.Server | None = None
        self._tasks: list[asyncio.Task] = []
        self._sources = SourceFilter(c.sensor_sources)
        self._closed = asyncio.Event()
        self._token_budget = c.token_rate
        self._token_time = time.monotonic()
        self._last_status = (time.monotonic(), 0, 0)

    # -- start and stop ----------------------------------------------------
    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        cfg = self.cfg
        # The data socket is made here so that the fan-out can call its sendto() directly,
        # without the transport's per-datagram bookkeeping.
        sock = self._data_sock = _udp_socket(cfg.bind, cfg.port, socket.SO_SNDBUF, 4 << 20)
        t, _ = await loop.create_datagram_endpoint(lambda: _DataPort(self), sock=sock)
        self._transports.append(t)
        self._fanout = Fanout(sock)
        if cfg.multicast:
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, cfg.multicast_ttl)
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
            if cfg.bind not in ("", "0.0.0.0"):
                # Send the group's datagrams out of the interface the server is bound to.
                sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(cfg.bind))
        # layout 'none': no sensor ports; the frames come through publish() (a replay, an edge).
        ports = []
        for suit in self.suits:
            ports += suit.start(lambda port: _udp_socket(cfg.sensor_bind, port, socket.SO_RCVBUF, 1 << 20))
        self._tcp = await asyncio.start_server(self._handle, cfg.bind, cfg.port, limit=P.MAX_CONTROL * 4)
        self._tasks.append(asyncio.ensure_future(self._status_lines()))
        self._tasks.append(asyncio.ensure_future(self._panels()))
        log.info("listening on %s:%d (TCP control, UDP data); sensors on UDP %s %s, from %s",
                 cfg.bind, cfg.port, ",".join(map(str, ports)) or "none", cfg.layout, ", ".join(sorted(self._sources)))
        if len(self.suits) > 1:
            log.info("performers: %s", ", ".join(s.name if cfg.layout == "none" else
                                                 f"{s.name} (sensors from UDP {s.sensor_port})" for s in self.suits))
        if any(s.bank.nominal for s in self.suits) and cfg.layout != "none":
            log.warning("no calibration file: the sensors run on their converters' nominal scale, so "
                        "orientations may drift or be off (make one with hanim-calibrate, or hanim-sim "
                        "--calibration-out for simulated sensors)")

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
            self._drop(c, "server shutting down", code="shutdown")
        if self._tcp is not None:
            self._tcp.close()
        for suit in self.suits:
            suit.close()
        for t in self._transports:
            t.close()
        for task in self._tasks:
            task.cancel()
        self._closed.set()

    # -- the performers' frames ------------------------------------------------
    @property
    def hub(self):
        """The first performer's hub (a server of one performer has only it)."""
        return self.suits[0].hub

    @property
    def bank(self):
        return self.suits[0].bank

    @property
    def source(self):
        return self.suits[0].source

    @source.setter
    def source(self, value) -> None:
        self.suits[0].source = value

    @property
    def seq(self) -> int:
        return self.suits[0].seq

    def suit(self, name: str):
        return next((s for s in self.suits if s.name == name), None)

    def publish(self, frames: list[bytes], performer: int | None = None) -> None:
        """Send frames made elsewhere (data datagrams, encoded) to the clients of their performer:
        ``performer``, or the one each frame names (its byte 5)."""
        if performer is not None:
            self.suits[performer].publish(frames)
            return
        for f in frames:
            pid = f[5] if len(f) > 5 else 0
            (self.suits[pid] if pid < len(self.suits) else self.suits[0]).publish([f])

    def request_reset(self, kind: str, by: str, performer: int = 0) -> None:
        """A reset asked for by the server's own input (a tracker's button): after the countdown, as any."""
        log.info("%s reset asked for by %s", kind, by)
        self.suits[performer].request_reset(kind, by)

    def panel(self, now: float) -> list[dict]:
        return [row for suit in self.suits for row in suit.panel(now)]

    async def _panels(self) -> None:
        while True:
            await asyncio.sleep(self.cfg.panel_interval)
            rows = self.panel(time.monotonic())[:E.MAX_PANEL]
            for c in list(self.clients.values()):
                if c.conn.state is P.State.STREAMING:
                    c.conn.panel(rows)
                    self._write(c)

    def set_upstream(self, state: str, reason: str) -> None:
        """Tell every client where this server's frames come from is down or back (an edge's NATS)."""
        self.upstream = {"upstream": state, "reason": reason}
        if state == "connected":
            log.info("upstream connected again")
        else:
            log.warning("upstream %s: %s", state, reason)
        for c in list(self.clients.values()):
            if c.conn.state is P.State.STREAMING:
                c.conn.status(self.upstream)
                self._write(c)

    def _follows(self, client: _Client, pid: int) -> bool:
        return client.performers is None or pid in client.performers

    def relay_reset(self, seq: int, by: str, kind: str = "full", performer: int = 0) -> None:
        """Tell the clients of a performer of a reset that takes effect at its frame ``seq``."""
        self.stats.resets += 1
        name = self.suits[performer].name if len(self.suits) > 1 else ""
        for listener in self.listeners:
            listener.on_event({"type": "reset", "seq": seq, "by": by, "kind": kind}, performer)
        for c in list(self.clients.values()):
            if self._follows(c, performer):
                c.conn.reset(seq, by, kind, name)
                self._write(c)

    def tell_pending(self, pending: E.ResetPending, performer: int) -> None:
        for listener in self.listeners:
            listener.on_event({"type": "reset_pending", "kind": pending.kind, "by": pending.by,
                               "delay": pending.delay, "state": pending.state, "reason": pending.reason}, performer)
        pending = dataclasses.replace(pending, performer=self.suits[performer].name if len(self.suits) > 1 else "")
        for c in list(self.clients.values()):
            if self._follows(c, performer):
                c.conn.reset_pending(pending)
                self._write(c)

    def _send_frames(self, frames: list[bytes], pid: int = 0) -> None:
        """Send each frame, encoded once, to every streaming client that follows its performer."""
        for listener in self.listeners:
            listener.on_frames(frames, pid)
        targets = self._targets(pid)
        for frame in frames:
            sent, drops = self._fanout.send(frame, targets)
            if self.cfg.multicast:
                try:
                    self._data_sock.sendto(frame, (self.cfg.multicast, self._multicast_port()))
                    sent += 1
                except OSError:
                    drops += 1
            self.stats.datagrams_out += sent
            self.stats.send_drops += drops

    def _targets(self, pid: int) -> list:
        """The proven data addresses of the streaming clients that follow performer ``pid``, rebuilt only
        when a client comes, goes or moves."""
        cached = self._target_cache.get(pid)
        if cached is None:
            cached = self._target_cache[pid] = [
                c.conn.addr for c in self.clients.values()
                if c.conn.state is P.State.STREAMING and c.conn.addr is not None and self._follows(c, pid)]
        return cached

    # -- clients: UDP ----------------------------------------------------------
    def _data_datagram(self, data: bytes, addr) -> None:
        probe = D.decode_probe(data)
        client = self.clients.get(probe[0]) if probe is not None else None
        if client is None:
            self.stats.bad_data_datagrams += 1
            return
        now = time.monotonic()
        token = client.conn.probe(probe[1], addr, now)
        if token is None:
            return
        # Tokens go to unproven addresses: no larger than the probe (both 24 bytes), and rate-limited.
        self._token_budget = min(self.cfg.token_rate, self._token_budget + (now - self._token_time) * self.cfg.token_rate)
        self._token_time = now
        if self._token_budget < 1.0:
            self.stats.tokens_limited += 1
            return
        self._token_budget -= 1.0
        try:
            self._data_sock.sendto(token, addr)
            self.stats.tokens_sent += 1
        except OSError:
            self.stats.send_drops += 1

    def _multicast_port(self) -> int:
        return self.cfg.multicast_port or self.ports[1] + 1

    def layout(self) -> E.Layout:
        mc = {"group": self.cfg.multicast, "port": self._multicast_port()} if self.cfg.multicast else None
        calibrated = (self.cfg.calibrated if self.cfg.calibrated is not None
                      else all(s.calibrated for s in self.suits))
        extra = {"calibrated": calibrated}
        if len(self.suits) > 1 or self.cfg.performers:
            extra["performers"] = [{"id": s.pid, "name": s.name} for s in self.suits]
        return E.Layout(self.cfg.names, self.cfg.parents, self.cfg.rate_hz, self.cfg.estimator, mc, extra)

    def _event(self, client: _Client, ev, now: float) -> None:
        conn = client.conn
        if isinstance(ev, E.Hello):
            if ev.performers is not None:
                unknown = [n for n in ev.performers if self.suit(n) is None]
                if unknown:
                    self._drop(client, f"no performer {', '.join(unknown)} here (there are: "
                               f"{', '.join(s.name for s in self.suits)})", code="protocol")
                    return
                client.performers = {self.suit(n).pid for n in ev.performers}
            self._login(client, ev.name)
        elif isinstance(ev, E.Proved):
            self._target_cache = {}
            log.info("client %d (%s, %s) %s %s:%d", conn.session, conn.name, client.peer,
                     "streaming to" if ev.first else "moved to", ev.addr[0], ev.addr[1])
        elif isinstance(ev, E.StatusRequest):
            conn.status(self.status())
        elif isinstance(ev, E.ResetRequest):
            if now - client.last_reset < self.cfg.reset_interval:
                self.stats.resets_limited += 1
                client.resets_dropped += 1
                return
            if client.resets_dropped:
                log.info("client %d (%s): %d reset requests dropped (at most one per %.1f s)", conn.session,
                         conn.name, client.resets_dropped, self.cfg.reset_interval)
                client.resets_dropped = 0
            client.last_reset = now
            log.info("%s reset asked for by client %d (%s)%s", ev.kind, conn.session, conn.name,
                     f", taken in {self.cfg.reset_delay:g} s" if self.cfg.reset_delay else "")
            if ev.performer and self.suit(ev.performer) is None:
                log.info("client %d (%s) asked to reset %s, which is no performer here", conn.session, conn.name,
                         ev.performer)
                return
            for suit in ([self.suit(ev.performer)] if ev.performer else
                         [s for s in self.suits if self._follows(client, s.pid)]):
                suit.request_reset(ev.kind, conn.name, now)
        elif isinstance(ev, E.AssignRequest):
            if now - client.last_assign < 0.1:  # each one sends every client a panel: at most 10 a second
                self.stats.assigns_limited += 1
                return
            client.last_assign = now
            if self.suits[0].source is None or not hasattr(self.suits[0].source, "assign"):
                log.info("client %d (%s) asked to assign a tracker, but this server has no trackers", conn.session,
                         conn.name)
                return
            try:
                self.suits[0].source.assign(ev.tracker, ev.joint or None)
            except HanimError as exc:
                log.info("client %d (%s): cannot assign %s: %s", conn.session, conn.name, ev.tracker, exc)
                return
            log.info("client %d (%s) put tracker %s on %s", conn.session, conn.name, ev.tracker, ev.joint or "no joint")
            rows = self.panel(now)[:E.MAX_PANEL]
            for c in list(self.clients.values()):
                if c.conn.state is P.State.STREAMING:
                    c.conn.panel(rows)
                    if c is not client:
                        self._write(c)
        elif isinstance(ev, E.Bye):
            self._drop(client, "said bye")

    # -- status --------------------------------------------------------------------
    def _frames_out(self) -> int:
        return sum(s.frames_out for s in self.suits)

    def _samples(self) -> int:
        return sum(s.hub.samples for s in self.suits)

    def status(self) -> dict:
        now = time.monotonic()
        t0, s0, f0 = self._last_status
        dt = max(now - t0, 1e-9)
        dec = [d for suit in self.suits for d in suit.decoders.values()]
        st = self.stats
        return {
            "clients": sum(1 for c in self.clients.values() if c.conn.state is P.State.STREAMING),
            "connections": len(self.clients),
            "samples_per_s": round((self.hub.samples - s0) / dt, 1),
            "frames_per_s": round((self._frames_out() - f0) / dt, 1),
            "samples": self._samples(), "frames": self._frames_out(),
            "lost_samples": sum(d.stats.lost for d in dec), "crc_errors": sum(d.stats.crc_errors for d in dec),
            "duplicate_samples": sum(d.stats.duplicates for d in dec),
            "late_samples": sum(d.stats.late for d in dec),
            "bytes_skipped": sum(d.stats.bytes_skipped for d in dec),
            "rejected_samples": sum(int(u.bank.rejected.sum()) for u in self.suits),
            "estimator_resets": sum(int(u.bank.resets.sum()) for u in self.suits),
            "rejected_sensor_datagrams": st.rejected_sensor_datagrams,
            "bad_data_datagrams": st.bad_data_datagrams, "protocol_errors": st.protocol_errors,
            "send_drops": st.send_drops, "busy": st.busy, "slow_dropped": st.slow_dropped,
            "stale": self.suits[0].stale(now), "calibrated": self.layout().extra["calibrated"],
        }

    async def _status_lines(self) -> None:
        while True:
            await asyncio.sleep(self.cfg.status_interval)
            st = self.status()
            log.info("clients %d | in %.0f samples/s | out %.0f frames/s | lost %d, dup %d, late %d, crc %d, "
                     "rejected %d | send drops %d | stale %s%s", st["clients"], st["samples_per_s"],
                     st["frames_per_s"], st["lost_samples"], st["duplicate_samples"], st["late_samples"],
                     st["crc_errors"], st["rejected_sensor_datagrams"], st["send_drops"],
                     ",".join(self.cfg.names[k] for k in st["stale"]) or "none",
                     "" if st["calibrated"] else " | NOMINAL calibration")
            self._last_status = (time.monotonic(), self._samples(), self._frames_out())
