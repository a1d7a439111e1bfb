"""Every decision of the MUTUP server, sans-I/O: the time and what arrived in, typed actions out.

Like h11's ``Connection``, :class:`ServerCore` owns the server's state and decides; the asyncio
layer (:mod:`.server`) reads sockets, calls it with the time, and does what it returns: write
these bytes to a client (:class:`SendControl`), send a token datagram (:class:`SendDatagram`),
send frames to these data addresses (:class:`SendFrames`), close a client (:class:`Close`), tell
the listeners (:class:`Notify`), pass a reset to the source that decides it
(:class:`ForwardReset`), put a tracker on a joint (:class:`Assign`). Nothing here touches a
socket, an event loop or the clock.

What it decides:

* **admission**: the pre-login pool (per address, the oldest evicted when full), login (the
  client limit, per address), the handshake and keepalive deadlines (:mod:`.protocol`);
* **routing**: each performer's frames to the proven data addresses of the clients that follow it;
* **performers' data**: sensor datagrams from allowed sources, decoded (:mod:`~hanim_tools.marg.frames`)
  into the performer's hub (:mod:`.hub`), or frames made elsewhere (an edge, a replay, trackers),
  numbered per performer;
* **resets**: rate-limited per client, counted down (:mod:`.resets`), taken at a frame, told to
  every client of the performer;
* **rates**: tokens to unproven addresses (a bucket for all), resets, assignments;
* **status**: one :class:`~.events.ServerStatus` for every performer.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass

import numpy as np

from hanim_tools.errors import HanimError, ProtocolError
from hanim_tools.marg.bank import SensorBank
from hanim_tools.marg.calibration import Calibration
from hanim_tools.marg.frames import CounterClock, Decoder
from hanim_tools.mutup import datagrams as D
from hanim_tools.mutup import events as E
from hanim_tools.mutup import protocol as P
from hanim_tools.mutup.hub import Hub, HubConfig
from hanim_tools.mutup.resets import ResetScheduler, Take
from hanim_tools.mutup.udp import SourceFilter
from hanim_tools.skeleton import ANDY15_NAMES, ANDY15_PARENTS

__all__ = [
    "ServerConfig", "ServerCore", "ServerStats", "PerformerSpec",
    "SendControl", "SendDatagram", "SendFrames", "Close", "Refuse", "Notify", "ForwardReset", "Assign",
]

log = logging.getLogger("hanim_tools.mutup.server")


@dataclass(frozen=True)
class PerformerSpec:
    """One performer: its name, the first port of its suit of sensors, its own calibration (or None)."""

    name: str
    sensor_port: int = 8000
    calibration: Calibration | None = None

    SUIT_SPACING = 20  # the default first sensor port of performer k: the base port + 20 k

    @staticmethod
    def parse(text: str, index: int, base_port: int) -> tuple[str, int, str]:
        """``NAME[:PORT[:CALIBRATION]]`` (the ``--performer`` option) as (name, first sensor port,
        calibration file or ''); the port defaults to ``base_port + 20 × index``."""
        name, _, rest = text.partition(":")
        port_text, _, cal_file = rest.partition(":")
        if port_text and not (port_text.isdigit() and 0 < int(port_text) < 65536):
            raise HanimError(f"--performer {text!r}: expected NAME[:PORT[:CALIBRATION]]")
        if not E.PERFORMER_NAME.match(name):
            raise HanimError(f"--performer {text!r}: a name of letters, digits, '-' and '_' (at most 32)")
        return name, int(port_text) if port_text else base_port + PerformerSpec.SUIT_SPACING * index, cal_file


@dataclass
class ServerConfig:
    bind: str = "127.0.0.1"
    port: int = 7000  # TCP control and UDP data
    sensor_port: int = 8000  # first sensor port (layout 'sensor': one per sensor)
    layout: str = "sensor"  # 'sensor'/'compact' (a port per sensor), 'frame' (one port), 'none' (no sensors here)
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
    calibrated: bool | None = None  # what the welcome says of the sensors' calibration (None: the banks')
    panel_interval: float = 1.0  # seconds between sensor panel messages to clients
    # Several performers (PerformerSpec or (name, port[, calibration]) each); empty: one, "default", on sensor_port.
    performers: tuple = ()
    secret: bytes | None = None
    stale_after: float = 0.2
    keepalive: float = 2.0
    client_timeout: float = 6.0
    status_interval: float = 5.0
    coalesce: float = 0.002
    heartbeat: float = 0.1
    token_rate: float = 1000.0  # token datagrams per second, all sessions together
    assign_interval: float = 0.1  # each assignment sends every client a panel: at most 10 a second
    multicast: str | None = None
    multicast_port: int = 0  # 0: the client port + 1
    multicast_ttl: int = 1

    @property
    def n_sensors(self) -> int:
        return len(self.names)

    def performer_specs(self) -> list[PerformerSpec]:
        specs = self.performers or (PerformerSpec(E.DEFAULT_PERFORMER, self.sensor_port),)
        out = [s if isinstance(s, PerformerSpec) else PerformerSpec(*s) for s in specs]
        names = [s.name for s in out]
        if len(set(names)) != len(names) or not all(E.PERFORMER_NAME.match(n) for n in names) \
                or not 1 <= len(names) <= E.MAX_PERFORMERS:
            raise HanimError(f"performers need distinct names of letters, digits, '-' and '_' (at most "
                             f"{E.MAX_PERFORMERS}), got {names}")
        return out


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


# -- actions -----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SendControl:
    """Write these bytes to the client's control link."""

    session: int
    data: bytes


@dataclass(frozen=True)
class Refuse:
    """A connection that was not admitted: write these bytes to it and close it."""

    data: bytes


@dataclass(frozen=True)
class SendDatagram:
    """Send one datagram (a token) from the data socket to ``addr``."""

    addr: tuple
    data: bytes


@dataclass(frozen=True)
class SendFrames:
    """Send each frame to every address of ``targets`` (and to the multicast group, if any), and tell
    the listeners."""

    performer: int
    frames: tuple[bytes, ...]
    targets: tuple


@dataclass(frozen=True)
class Close:
    """Close the client's connection (after writing what came before)."""

    session: int
    reason: str


@dataclass(frozen=True)
class Notify:
    """Tell the listeners (a NATS publisher) of a reset taken or pending."""

    performer: int
    event: E.ResetNotice | E.ResetPending


@dataclass(frozen=True)
class ForwardReset:
    """This performer's resets are decided where its frames come from (an edge's origin): pass it on."""

    performer: int
    kind: str
    by: str


@dataclass(frozen=True)
class Assign:
    """Put a tracker on a joint (``joint`` empty: take it off), as the client ``session`` asked."""

    session: int
    tracker: str
    joint: str


# -- state -------------------------------------------------------------------------------------------


class _Client:
    __slots__ = ("conn", "peer", "logged_in", "performers", "last_reset", "resets_dropped", "last_assign")

    def __init__(self, conn: P.ServerConnection, peer: str) -> None:
        self.conn = conn
        self.peer = peer
        self.logged_in = False
        self.performers: set[int] | None = None  # the performers it follows (None: all)
        self.last_reset = -float("inf")
        self.resets_dropped = 0
        self.last_assign = -float("inf")


class _Performer:
    """One performer's side of the core: its hub (sensors decoded here) or the frames made elsewhere."""

    def __init__(self, pid: int, spec: PerformerSpec, cfg: ServerConfig) -> None:
        self.pid = pid
        self.name = spec.name
        self.sensor_port = spec.sensor_port
        cal = spec.calibration if spec.calibration is not None else cfg.calibration
        self.sensors = cfg.layout != "none"
        # Without sensor ports the bank estimates nothing; the welcome names the source's estimator.
        self.bank = SensorBank(cal, cfg.rate_hz, estimator=cfg.estimator if self.sensors else "quest",
                               n_sensors=cfg.n_sensors)
        self.hub = Hub(self.bank, HubConfig(cfg.n_sensors, cfg.stale_after, cfg.coalesce, cfg.heartbeat,
                                            performer=pid))
        self.resets = ResetScheduler(cfg.reset_delay, cfg.reset_when_still, cfg.reset_still_timeout)
        self.upstream_resets = False  # True: its source decides resets (an edge: the origin's countdown)
        clock = CounterClock()  # compact samples carry 4 counter bits: one clock for the suit's streams
        n_ports = cfg.n_sensors if cfg.layout in ("sensor", "compact") else 1
        self.decoders = [] if not self.sensors else [
            Decoder(k, clock) if cfg.layout == "compact" else Decoder() for k in range(n_ports)]
        self.published_seq = 0
        self.published = 0
        n = cfg.n_sensors
        self.quats = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))  # frames made elsewhere: the latest of each sensor
        self.status = np.full(n, D.STATUS_NOT_SEEN, dtype=np.uint8)
        self.heard = -float("inf")
        self.rows: list[dict] = []  # the panel rows its source gave

    @property
    def seq(self) -> int:
        """The sequence number of this performer's newest frame."""
        return self.hub.seq if self.sensors else self.published_seq

    @property
    def frames_out(self) -> int:
        return self.hub.frames if self.sensors else self.published

    @property
    def calibrated(self) -> bool:
        return not self.bank.nominal


class ServerCore:
    """The server's decisions. Every method takes ``now`` (monotonic seconds) where time matters and
    returns the actions to do, in order."""

    def __init__(self, config: ServerConfig) -> None:
        self.cfg = c = config
        if len(c.parents) != len(c.names):
            raise ValueError("the skeleton needs one parent per joint")
        specs = c.performer_specs()
        self.performers = [_Performer(k, s, c) for k, s in enumerate(specs)]
        self.roster = E.Roster(tuple((p.pid, p.name) for p in self.performers))
        self.timeouts = P.Timeouts(login=c.login_timeout, handshake=c.handshake_timeout, keepalive=c.keepalive,
                                   client=c.client_timeout)
        self.stats = ServerStats()
        self.sources = SourceFilter(c.sensor_sources)
        self.udp_port = 0  # the data port actually bound (the welcome names it)
        self.upstream = E.Upstream("connected", "")
        self._clients: dict[int, _Client] = {}
        self._pending_by_ip: dict[str, int] = {}
        self._sessions = 0
        self._targets: dict[int, tuple] = {}
        self._token_budget = c.token_rate
        self._token_time = -float("inf")
        self._next_panel = 0.0
        self._next_status = 0.0
        self._rate = (0.0, 0, 0)  # (time, samples, frames) of the last status line

    # -- the clients' control links --------------------------------------------------------------------
    def accept(self, peer: str, now: float) -> tuple[int | None, list]:
        """A new TCP connection from ``peer``: its session (None: refused) and the actions."""
        cfg = self.cfg
        if self._pending_by_ip.get(peer, 0) >= cfg.pending_per_address:
            self.stats.busy += 1
            return None, [Refuse(P.encode_control({"type": "error", "code": "busy",
                                                   "reason": f"too many connections logging in from {peer}"}))]
        out: list = []
        pending = [cl for cl in self._clients.values() if not cl.logged_in]
        if len(pending) >= cfg.max_pending:
            # A full pool makes room by dropping its oldest member: an attacker must then open
            # connections faster than a real client logs in to keep it out.
            oldest = min(pending, key=lambda cl: cl.conn.created)
            self.stats.pending_evicted += 1
            out += self._drop(oldest, "pre-login pool full; oldest dropped", code="busy")
        self._sessions = (self._sessions + 1) & 0xFFFFFFFF or 1
        conn = P.ServerConnection(secret=cfg.secret, now=now, session=self._sessions, timeouts=self.timeouts)
        client = _Client(conn, peer)
        self._clients[conn.session] = client
        self._pending_by_ip[peer] = self._pending_by_ip.get(peer, 0) + 1
        self.stats.clients_total += 1
        return conn.session, out + self._flush(client)

    def has(self, session: int) -> bool:
        return session in self._clients

    def deadline(self, session: int) -> float:
        """When :meth:`expire` has something to do for this client."""
        client = self._clients.get(session)
        return client.conn.next_deadline() if client is not None else 0.0

    def receive(self, session: int, data: bytes, now: float) -> list:
        """Bytes from a client's control link."""
        client = self._clients.get(session)
        if client is None:
            return []
        try:
            events = client.conn.receive(data, now)
        except ProtocolError as exc:
            self.stats.protocol_errors += 1
            return self._drop(client, str(exc), code=exc.code)
        out: list = []
        for ev in events:
            out += self._event(client, ev, now)
            if session not in self._clients:
                return out
        return out + self._flush(client)

    def expire(self, session: int, now: float) -> list:
        """The client's deadline passed: a ping, or a drop for a link that timed out."""
        client = self._clients.get(session)
        if client is None:
            return []
        code = client.conn.tick(now)
        if code is None:
            return self._flush(client)
        if client.conn.state is P.State.STREAMING:
            self.stats.timed_out += 1
            return self._drop(client, "client stopped answering", code="timeout")
        self.stats.handshake_timeouts += 1
        return self._drop(client, "handshake timeout", code="timeout")

    def lost(self, session: int, reason: str) -> list:
        """The connection ended (closed by the peer, an error): forget it, say nothing."""
        client = self._clients.get(session)
        return self._drop(client, reason) if client is not None else []

    def slow(self, session: int, reason: str) -> list:
        """The client does not read its control link (its queue passed the limit, or a write did not drain)."""
        client = self._clients.get(session)
        if client is None:
            return []
        self.stats.slow_dropped += 1
        return self._drop(client, reason, code="slow", say=False)

    def shutdown(self) -> list:
        """Say bye to every client."""
        out: list = []
        for client in list(self._clients.values()):
            out += self._drop(client, "server shutting down", code="shutdown")
        return out

    def _flush(self, client: _Client) -> list:
        data = client.conn.data_to_send()
        return [SendControl(client.conn.session, data)] if data else []

    def _drop(self, client: _Client, reason: str, *, code: str | None = None, say: bool = True) -> list:
        """Forget a client; with ``code``, tell it why (error, or bye for a shutdown) when ``say``."""
        if self._clients.pop(client.conn.session, None) is None:
            return []
        if not client.logged_in:
            self._unpend(client)
        self._targets = {}
        out: list = []
        if say and code is not None and client.conn.state is not P.State.CLOSED:
            if code == "shutdown":
                client.conn.bye(reason)
            else:
                client.conn.error(code, reason)
        data = client.conn.data_to_send()
        if data and say:
            out.append(SendControl(client.conn.session, data))
        client.conn.close()
        log.info("client %d (%s) left: %s", client.conn.session, client.peer, reason)
        return out + [Close(client.conn.session, reason)]

    def _unpend(self, client: _Client) -> None:
        n = self._pending_by_ip.get(client.peer, 0) - 1
        if n > 0:
            self._pending_by_ip[client.peer] = n
        else:
            self._pending_by_ip.pop(client.peer, None)

    def _login(self, client: _Client, name: str) -> list:
        """Hello accepted: move from the pre-login pool to the clients, if there is room."""
        cfg = self.cfg
        ip = client.peer
        self._unpend(client)
        client.logged_in = True
        logged = [c for c in self._clients.values() if c.logged_in and c is not client]
        if len(logged) >= cfg.max_clients:
            reason = f"the server is full ({cfg.max_clients} clients)"
        elif sum(1 for c in logged if c.peer == ip) >= cfg.per_address:
            reason = f"too many clients from {ip} (limit {cfg.per_address})"
        else:
            client.conn.welcome(self.udp_port, self.layout())
            log.info("client %d (%s, %s) joined", client.conn.session, name, ip)
            return []
        self.stats.busy += 1
        return self._drop(client, reason, code="busy")

    def _follows(self, client: _Client, pid: int) -> bool:
        return client.performers is None or pid in client.performers

    def _streaming(self):
        return [c for c in self._clients.values() if c.conn.state is P.State.STREAMING]

    def _event(self, client: _Client, ev, now: float) -> list:
        conn = client.conn
        if isinstance(ev, E.Hello):
            if ev.performers is not None:
                unknown = [n for n in ev.performers if self.roster.id_of(n) is None]
                if unknown:
                    return self._drop(client, f"no performer {', '.join(unknown)} here (there are: "
                                      f"{', '.join(self.roster.names)})", code="protocol")
                client.performers = {self.roster.id_of(n) for n in ev.performers}
            return self._login(client, ev.name)
        if isinstance(ev, E.Proved):
            self._targets = {}
            log.info("client %d (%s, %s) %s %s:%d", conn.session, conn.name, client.peer,
                     "streaming to" if ev.first else "moved to", ev.addr[0], ev.addr[1])
            return []
        if isinstance(ev, E.StatusRequest):
            conn.status(self.status(now).to_json())
            return []
        if isinstance(ev, E.ResetRequest):
            return self._reset_request(client, ev, now)
        if isinstance(ev, E.AssignRequest):
            if now - client.last_assign < self.cfg.assign_interval:
                self.stats.assigns_limited += 1
                return []
            client.last_assign = now
            return [Assign(conn.session, ev.tracker, ev.joint)]
        if isinstance(ev, E.Bye):
            return self._drop(client, "said bye")
        return []

    def _reset_request(self, client: _Client, ev: E.ResetRequest, now: float) -> list:
        conn = client.conn
        if now - client.last_reset < self.cfg.reset_interval:
            self.stats.resets_limited += 1
            client.resets_dropped += 1
            return []
        if client.resets_dropped:
            log.info("client %d (%s): %d reset requests dropped (at most one per %.1f s)", conn.session,
                     conn.name, client.resets_dropped, self.cfg.reset_interval)
            client.resets_dropped = 0
        client.last_reset = now
        log.info("%s reset asked for by client %d (%s)%s", ev.kind, conn.session, conn.name,
                 f", taken in {self.cfg.reset_delay:g} s" if self.cfg.reset_delay else "")
        if ev.performer:
            pid = self.roster.id_of(ev.performer)
            if pid is None:
                log.info("client %d (%s) asked to reset %s, which is no performer here", conn.session, conn.name,
                         ev.performer)
                return []
            pids = [pid]
        else:
            pids = [p.pid for p in self.performers if self._follows(client, p.pid)]
        out: list = []
        for pid in pids:
            out += self.request_reset(pid, ev.kind, conn.name, now)
        return out

    # -- the clients' data links ------------------------------------------------------------------------
    def datagram(self, data: bytes, addr: tuple, now: float) -> list:
        """A datagram on the data port: a client's probe gets a token for its source address."""
        probe = D.decode_probe(data)
        client = self._clients.get(probe[0]) if probe is not None else None
        if client is None:
            self.stats.bad_data_datagrams += 1
            return []
        token = client.conn.probe(probe[1], addr, now)
        if token is None:
            return []
        # Tokens go to unproven addresses: no larger than the probe (both 24 bytes), and rate-limited.
        rate = self.cfg.token_rate
        self._token_budget = min(rate, self._token_budget + (now - self._token_time) * rate)
        self._token_time = now
        if self._token_budget < 1.0:
            self.stats.tokens_limited += 1
            return []
        self._token_budget -= 1.0
        self.stats.tokens_sent += 1
        return [SendDatagram(addr, token)]

    def targets(self, pid: int) -> tuple:
        """The proven data addresses of the streaming clients that follow performer ``pid``, rebuilt only
        when a client comes, goes or moves."""
        cached = self._targets.get(pid)
        if cached is None:
            cached = self._targets[pid] = tuple(
                c.conn.addr for c in self._streaming() if c.conn.addr is not None and self._follows(c, pid))
        return cached

    def sent(self, datagrams: int, drops: int) -> None:
        """What the I/O layer managed to send (for the status)."""
        self.stats.datagrams_out += datagrams
        self.stats.send_drops += drops

    # -- the performers' data ------------------------------------------------------------------------------
    def performer(self, name: str) -> int | None:
        return self.roster.id_of(name)

    def sensor_datagram(self, pid: int, port_index: int, data: bytes, addr: tuple, now: float, now_us: int) -> list:
        """A datagram that reached sensor port ``port_index`` of performer ``pid``'s suit."""
        if addr[0] not in self.sources:
            self.stats.rejected_sensor_datagrams += 1
            return []
        p = self.performers[pid]
        samples = p.decoders[port_index].feed(data)
        if not samples:
            return []
        return self._hub_frames(p, p.hub.add(samples, now, now_us))

    def frames(self, pid: int, frames: list[bytes], now: float, *, renumber: bool = False) -> list:
        """Frames made elsewhere (encoded data datagrams: trackers, a replay, an edge), sent as performer
        ``pid``'s (its byte 5); ``renumber``: give them this server's sequence numbers (an edge, whose
        origin may restart)."""
        if not frames:
            return []
        p = self.performers[pid]
        out = []
        for f in frames:
            if len(f) > 5 and f[5] != pid:
                f = f[:5] + bytes((pid,)) + f[6:]
            if renumber:
                p.published_seq = (p.published_seq + 1) & 0xFFFFFFFF
                f = D.restamp(f, p.published_seq)
            else:
                p.published_seq = int.from_bytes(f[6:10], "little")
            out.append(f)
        p.published += len(out)
        p.heard = now
        try:
            last = D.decode_frame(out[-1], self.cfg.n_sensors)
            p.quats, p.status = last.quats, last.status
        except ProtocolError:
            pass
        return [SendFrames(pid, tuple(out), self.targets(pid))]

    def set_panel(self, rows: list[dict], now: float, push: bool = False) -> list:
        """The panel rows of a source (its trackers), sent with the next panel, or at once (``push``:
        an assignment changed them)."""
        self.performers[0].rows = list(rows)
        return self._panels(now) if push else []

    def _hub_frames(self, p: _Performer, frames: list[bytes]) -> list:
        out: list = []
        for ev in p.hub.take_events():
            name = self.cfg.names[ev.sensor]
            if ev.state == "invalid":
                log.warning("%s: sensor %d (%s): degenerate samples rejected; its estimate is held",
                            self._who(p), ev.sensor, name)
            elif ev.state in ("stale", "live"):
                log.info("%s: sensor %d (%s) is %s", self._who(p), ev.sensor, name, ev.state)
        if frames:
            out.append(SendFrames(p.pid, tuple(frames), self.targets(p.pid)))
        return out

    def _who(self, p: _Performer) -> str:
        return f"performer {p.pid} ({p.name})"

    def latest(self, pid: int, now: float) -> tuple[np.ndarray, np.ndarray]:
        """A performer's latest sensor orientations (n, 4) and which are live."""
        p = self.performers[pid]
        if p.sensors:
            return p.hub.quats, now - p.hub.last_seen <= self.cfg.stale_after
        live = (p.status & (D.STATUS_STALE | D.STATUS_NOT_SEEN)) == 0
        if now - p.heard > self.cfg.stale_after:
            live = np.zeros_like(live)
        return p.quats, live

    def stale(self, pid: int, now: float) -> list[int]:
        p = self.performers[pid]
        if p.sensors:
            return p.hub.stale(now)
        return [int(k) for k in np.flatnonzero(~self.latest(pid, now)[1])]

    # -- resets ----------------------------------------------------------------------------------------
    def request_reset(self, pid: int, kind: str, by: str, now: float) -> list:
        """A reset of performer ``pid`` asked for (by a client, a tracker's button, NATS): after the
        countdown, as any; a performer whose resets are decided upstream passes it on."""
        p = self.performers[pid]
        if p.upstream_resets:
            return [ForwardReset(pid, kind, by)]
        return self._reset_actions(p, p.resets.request(kind, by, now))

    def relay_reset(self, pid: int, kind: str, by: str) -> list:
        """A reset taken where this performer's frames come from (an edge's origin): told to its clients,
        taken at the performer's next frame here."""
        p = self.performers[pid]
        return self._take(p, E.ResetNotice(p.seq + 1, by, kind, p.name))

    def relay_pending(self, pid: int, pending: E.ResetPending) -> list:
        return self._tell_pending(self.performers[pid], pending)

    def _reset_actions(self, p: _Performer, actions: list) -> list:
        out: list = []
        for a in actions:
            if isinstance(a, Take):
                log.info("%s reset%s by %s taken at frame %d", a.kind, self._of(p), a.by, p.seq)
                out += self._take(p, E.ResetNotice(p.seq, a.by, a.kind, p.name))
                continue
            if a.state == "cancelled":
                log.info("%s reset%s by %s cancelled: %s", a.kind, self._of(p), a.by, a.reason)
            elif a.state == "waiting":
                log.info("%s reset%s by %s waits for the body to keep still", a.kind, self._of(p), a.by)
            out += self._tell_pending(p, a)
        return out

    def _of(self, p: _Performer) -> str:
        return "" if self.roster.single else f" of {p.name}"

    def _take(self, p: _Performer, notice: E.ResetNotice) -> list:
        self.stats.resets += 1
        out: list = [Notify(p.pid, notice)]
        for c in list(self._clients.values()):
            if self._follows(c, p.pid):
                c.conn.reset(notice)
                out += self._flush(c)
        return out

    def _tell_pending(self, p: _Performer, pending: E.ResetPending) -> list:
        pending = dataclasses.replace(pending, performer=p.name)
        out: list = [Notify(p.pid, pending)]
        for c in list(self._clients.values()):
            if self._follows(c, p.pid):
                c.conn.reset_pending(pending)
                out += self._flush(c)
        return out

    # -- time ------------------------------------------------------------------------------------------
    def next_deadline(self) -> float:
        """When :meth:`tick` has something to do next."""
        when = min(self._next_panel, self._next_status)
        for p in self.performers:
            if p.sensors:
                when = min(when, p.hub.next_deadline())
            if p.resets.pending:
                when = min(when, p.resets.next_poll)
        return when

    def tick(self, now: float, now_us: int) -> list:
        """What is due at ``now``: hub heartbeats and coalesced instants, reset countdowns, panels, the
        status line."""
        out: list = []
        for p in self.performers:
            if p.sensors and now >= p.hub.next_deadline():
                out += self._hub_frames(p, p.hub.tick(now, now_us))
            if p.resets.pending and now >= p.resets.next_poll:
                quats, live = self.latest(p.pid, now)
                out += self._reset_actions(p, p.resets.poll(now, quats, live))
        if now >= self._next_panel:
            out += self._panels(now)
        if now >= self._next_status:
            if self._next_status:
                self._status_line(now)
            else:
                self._rate = (now, self._samples(), self._frames_out())
            self._next_status = now + self.cfg.status_interval
        return out

    def _panels(self, now: float) -> list:
        self._next_panel = now + self.cfg.panel_interval
        rows = self.panel(now)[:E.MAX_PANEL]
        out: list = []
        for c in self._streaming():
            c.conn.panel(rows)
            out += self._flush(c)
        return out

    def panel(self, now: float) -> list[dict]:
        """The sensor panel: each MARG sensor's state, or the rows the performers' source gave."""
        rows: list[dict] = []
        for p in self.performers:
            if not p.sensors:
                rows += p.rows
                continue
            for k, joint in enumerate(self.cfg.names):
                seen = p.hub.last_seen[k]
                state = ("not seen" if seen == -float("inf") else
                         "live" if now - seen <= self.cfg.stale_after else "stale")
                ident = f"sensor {k}" if self.roster.single else f"{p.name} {k}"
                rows.append({"id": ident, "joint": joint, "state": state, "assigned": True, "battery": None})
        return rows

    def set_upstream(self, state: str, reason: str) -> list:
        """Tell every client where this server's frames come from is down or back (an edge's NATS)."""
        self.upstream = E.Upstream(state, reason)
        if state == "connected":
            log.info("upstream connected again")
        else:
            log.warning("upstream %s: %s", state, reason)
        out: list = []
        for c in self._streaming():
            c.conn.upstream(self.upstream)
            out += self._flush(c)
        return out

    # -- status ----------------------------------------------------------------------------------------
    def layout(self) -> E.Layout:
        mc = {"group": self.cfg.multicast, "port": self.multicast_port} if self.cfg.multicast else None
        calibrated = (self.cfg.calibrated if self.cfg.calibrated is not None
                      else all(p.calibrated for p in self.performers))
        return E.Layout(self.cfg.names, self.cfg.parents, self.cfg.rate_hz, self.cfg.estimator, mc,
                        calibrated=calibrated, roster=self.roster)

    @property
    def multicast_port(self) -> int:
        return self.cfg.multicast_port or self.udp_port + 1

    @property
    def calibrated(self) -> bool:
        return self.layout().calibrated is not False

    def _frames_out(self) -> int:
        return sum(p.frames_out for p in self.performers)

    def _samples(self) -> int:
        return sum(p.hub.samples for p in self.performers)

    def status(self, now: float) -> E.ServerStatus:
        t0, s0, f0 = self._rate
        dt = max(now - t0, 1e-9)
        dec = [d for p in self.performers for d in p.decoders]
        st = self.stats
        return E.ServerStatus(
            clients=len(self._streaming()), connections=len(self._clients),
            samples_per_s=round((self._samples() - s0) / dt, 1), frames_per_s=round((self._frames_out() - f0) / dt, 1),
            samples=self._samples(), frames=self._frames_out(),
            lost_samples=sum(d.stats.lost for d in dec), crc_errors=sum(d.stats.crc_errors for d in dec),
            duplicate_samples=sum(d.stats.duplicates for d in dec), late_samples=sum(d.stats.late for d in dec),
            bytes_skipped=sum(d.stats.bytes_skipped for d in dec),
            rejected_samples=sum(int(p.bank.rejected.sum()) for p in self.performers),
            estimator_resets=sum(int(p.bank.resets.sum()) for p in self.performers),
            rejected_sensor_datagrams=st.rejected_sensor_datagrams, bad_data_datagrams=st.bad_data_datagrams,
            protocol_errors=st.protocol_errors, send_drops=st.send_drops, busy=st.busy,
            slow_dropped=st.slow_dropped,
            stale={p.name: self.stale(p.pid, now) for p in self.performers},
            calibrated=self.calibrated)

    def _status_line(self, now: float) -> None:
        st = self.status(now)
        stale = ", ".join(f"{name}: {','.join(self.cfg.names[k] for k in ks)}" if not self.roster.single
                          else ",".join(self.cfg.names[k] for k in ks) for name, ks in st.stale.items() if ks)
        log.info("clients %d | in %.0f samples/s | out %.0f frames/s | lost %d, dup %d, late %d, crc %d, "
                 "rejected %d | send drops %d | stale %s%s", st.clients, st.samples_per_s, st.frames_per_s,
                 st.lost_samples, st.duplicate_samples, st.late_samples, st.crc_errors,
                 st.rejected_sensor_datagrams, st.send_drops, stale or "none",
                 "" if st.calibrated else " | NOMINAL calibration")
        self._rate = (now, self._samples(), self._frames_out())
