"""The clients' links, sans-I/O: who is connected, logged in and streaming, and where their frames go.

:class:`ClientLinks` is the part of the server's core (:mod:`.core`) that owns the control links
(one :class:`~.protocol.ServerConnection` each) and the proven data addresses: admission (the
pre-login pool, per address, the oldest evicted when full; login against the client limit, per
address), deadlines, drops and their reasons, tokens to unproven addresses (one bucket for all),
and the routing of each performer's frames to the clients that follow it. What a logged-in client
asks for (the status, a reset, an assignment) is handed back to the core, which decides.
"""

from __future__ import annotations

import logging
from typing import Callable

from hanim_tools.errors import ProtocolError
from hanim_tools.mutup import datagrams as D
from hanim_tools.mutup import events as E
from hanim_tools.mutup import protocol as P
from hanim_tools.mutup.actions import Close, Refuse, SendControl, SendDatagram
from hanim_tools.mutup.config import ServerConfig, ServerStats
from hanim_tools.mutup.limits import TokenBucket

__all__ = ["ClientLinks", "Client"]

log = logging.getLogger("hanim_tools.mutup.server")

_REQUESTS = (E.StatusRequest, E.ResetRequest, E.AssignRequest)
SILENT_AFTER = 0.5  # seconds a welcomed connection may say nothing before a newcomer may take its place


class Client:
    """One client's state in the core: its control link, address, the performers it follows, its rates."""

    __slots__ = ("conn", "peer", "logged_in", "performers", "last_reset", "resets_dropped", "last_assign",
                 "_status")

    def __init__(self, conn: P.ServerConnection, peer: str, status_rate: float = 10.0) -> None:
        self.conn = conn
        self.peer = peer
        self.logged_in = False
        self.performers: set[int] | None = None  # the performers it follows (None: all)
        self.last_reset = -float("inf")
        self.resets_dropped = 0
        self.last_assign = -float("inf")
        self._status = TokenBucket(status_rate, status_rate)  # a flood of requests gets no flood of replies

    def may_ask_status(self, now: float) -> bool:
        return self._status.take(now)

    def may_assign(self, now: float, interval: float) -> bool:
        if now - self.last_assign < interval:
            return False
        self.last_assign = now
        return True

    def may_reset(self, now: float, interval: float) -> bool:
        """At most one reset request per ``interval``; the ones dropped are counted until the next."""
        if now - self.last_reset < interval:
            self.drop_reset()
            return False
        return True

    def drop_reset(self) -> None:
        self.resets_dropped += 1

    def reset_taken(self, now: float) -> int:
        """Its request goes on: the number dropped since the last one (then zero)."""
        dropped, self.resets_dropped, self.last_reset = self.resets_dropped, 0, now
        return dropped


class ClientLinks:
    """Every client of the server. ``layout()`` gives the welcome's layout; ``roster`` names the
    performers a client may follow."""

    def __init__(self, config: ServerConfig, stats: ServerStats, roster: E.Roster,
                 layout: Callable[[], E.Layout]) -> None:
        c = self.cfg = config
        self.stats = stats
        self.roster = roster
        self.layout = layout
        self.udp_port = 0
        self.behind = 0.0  # seconds the server's last timer came late (the core says)
        self.timeouts = P.Timeouts(login=c.login_timeout, handshake=c.handshake_timeout, keepalive=c.keepalive,
                                   pong=c.pong_timeout, client=c.client_timeout)
        self._clients: dict[int, Client] = {}
        self._pending: dict[int, Client] = {}  # the connections still logging in, oldest first
        # the clients holding a slot (their data address proven), in all and by address: counted, not
        # searched, so that the 10,000th login costs what the first did
        self._logged = 0
        self._logged_by_ip: dict[str, int] = {}
        self._sessions = 0
        self._targets: dict[int, tuple] = {}
        self._tokens = TokenBucket(c.token_rate, c.token_rate)

    # -- who is here --------------------------------------------------------------------------------
    def has(self, session: int) -> bool:
        return session in self._clients

    def __len__(self) -> int:
        return len(self._clients)

    def follows(self, client: Client, pid: int) -> bool:
        return client.performers is None or pid in client.performers

    def streaming(self, part: int = 0, parts: int = 1) -> list[Client]:
        """The streaming clients; of ``parts`` slices by session, slice ``part``."""
        if parts > 1:
            return [c for s, c in self._clients.items() if s % parts == part and c.conn.state is P.State.STREAMING]
        return [c for c in self._clients.values() if c.conn.state is P.State.STREAMING]

    def followers(self, pid: int) -> list[Client]:
        """The clients past the welcome that follow performer ``pid``."""
        return [c for c in self._clients.values() if self.follows(c, pid)]

    def flush(self, session: int) -> list:
        client = self._clients.get(session)
        return self._flush(client) if client is not None else []

    def _flush(self, client: Client) -> list:
        data = client.conn.data_to_send()
        return [SendControl(client.conn.session, data)] if data else []

    def tell(self, clients, say: Callable[[P.ServerConnection], None]) -> list:
        """``say(conn)`` to each of ``clients``, and what that has them send."""
        out: list = []
        for c in clients:
            say(c.conn)
            out += self._flush(c)
        return out

    # -- control links ------------------------------------------------------------------------------
    def accept(self, peer: str, now: float) -> tuple[int, list]:
        """A new TCP connection from ``peer``: its session and the actions (a :class:`Refuse` of that
        session when it is not admitted: then it is no client, :meth:`has` says so).

        Connections that have not proven their data address are a pool of their own, per address and
        in all. When either is full, room is made by dropping a member that has made the least progress:
        one that has said nothing (the oldest first), or one welcomed that has been silent for half a second
        (a real client probes every 100 ms until it is proven, within milliseconds on a LAN). Only when no
        one can go is the newcomer refused.
        """
        cfg = self.cfg
        out: list = []
        pending = list(self._pending.values())
        for pool, limit, what in (([cl for cl in pending if cl.peer == peer], cfg.pending_per_address,
                                   f"too many connections logging in from {peer}"),
                                  (pending, cfg.pending_pool(), "pre-login pool full")):
            if len(pool) < limit:
                continue
            victim = self._evictable(pool, now)
            if victim is None:
                self.stats.busy += 1
                session = self._next_session()
                return session, [Refuse(session, P.encode_control({"type": "error", "code": "busy", "reason": what}))]
            self.stats.pending_evicted += 1
            out += self._drop(victim, f"{what}; made room for a newer connection", code="busy")
            pending.remove(victim)
        conn = P.ServerConnection(secret=cfg.secret, now=now, session=self._next_session(), timeouts=self.timeouts)
        client = Client(conn, peer, cfg.status_rate)
        self._clients[conn.session] = client
        self._pending[conn.session] = client
        self.stats.clients_total += 1
        return conn.session, out + self._flush(client)

    def _next_session(self) -> int:
        self._sessions = (self._sessions + 1) & 0xFFFFFFFF or 1
        return self._sessions

    @staticmethod
    def _evictable(pool: list, now: float):
        """Of connections still logging in, the one to drop for a newcomer (None: none may go, and the
        newcomer is told to wait): the oldest that has said nothing since its challenge, else the oldest
        welcomed one silent for :data:`SILENT_AFTER`. (Sparing the silent for half a second too let a
        flood of silent connections keep a real client out past 2 s on a busy machine; what had made a
        crowd thrash was its clients coming back every 0.2 s when told to wait.)"""
        silent = [cl for cl in pool if cl.conn.state is P.State.CHALLENGED]
        if silent:
            return min(silent, key=lambda cl: cl.conn.created)
        stalled = [cl for cl in pool if cl.conn.state is P.State.WELCOMED and now - cl.conn.last_heard > SILENT_AFTER]
        return min(stalled, key=lambda cl: cl.conn.created) if stalled else None

    def deadline(self, session: int) -> float:
        client = self._clients.get(session)
        return client.conn.next_deadline() if client is not None else 0.0

    def receive(self, session: int, data: bytes, now: float) -> tuple[list, list]:
        """Bytes from a client's control link: (actions, [(client, request)] for the core to decide)."""
        client = self._clients.get(session)
        if client is None:
            return [], []
        try:
            events = client.conn.receive(data, now)
        except ProtocolError as exc:
            self.stats.protocol_errors += 1
            return self._drop(client, str(exc), code=exc.code), []
        out: list = []
        requests: list = []
        for ev in events:
            if isinstance(ev, _REQUESTS):
                requests.append((client, ev))
            else:
                out += self._event(client, ev)
            if session not in self._clients:
                return out, []
        return out, requests

    def _event(self, client: Client, ev) -> list:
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
            if ev.first:
                out = self._proved(client)
                if out:
                    return out
            self._targets = {}
            log.info("client %d (%s, %s) %s %s:%d", conn.session, conn.name, client.peer,
                     "streaming to" if ev.first else "moved to", ev.addr[0], ev.addr[1])
            return []
        if isinstance(ev, E.Bye):
            return self._drop(client, "said bye")
        return []

    def _room(self, client: Client) -> str | None:
        """Why there is no room for ``client`` among the clients that stream (None: there is): only a
        client whose data address is proven holds a slot, so hellos that never prove hold none."""
        cfg = self.cfg
        itself = 1 if client.logged_in else 0
        if self._logged - itself >= cfg.max_clients:
            return f"the server is full ({cfg.max_clients} clients)"
        if self._logged_by_ip.get(client.peer, 0) - itself >= cfg.per_address:
            return f"too many clients from {client.peer} (limit {cfg.per_address})"
        return None

    def _login(self, client: Client, name: str) -> list:
        """Hello accepted: the welcome, if there is room; the slot is the client's once it proves its address."""
        reason = self._room(client)
        if reason is None:
            client.conn.welcome(self.udp_port, self.layout())
            log.info("client %d (%s, %s) joined", client.conn.session, name, client.peer)
            return []
        self.stats.busy += 1
        return self._drop(client, reason, code="busy")

    def _proved(self, client: Client) -> list:
        """Its data address proven: it takes a slot now, if one is left (several may have raced for it)."""
        reason = self._room(client)
        if reason is not None:
            self.stats.busy += 1
            return self._drop(client, reason, code="busy")
        self._unpend(client)
        client.logged_in = True
        self._logged += 1
        self._logged_by_ip[client.peer] = self._logged_by_ip.get(client.peer, 0) + 1
        return []

    def expire(self, session: int, now: float) -> list:
        """The client's deadline passed: a ping, or a drop for a link that timed out."""
        client = self._clients.get(session)
        if client is None:
            return []
        code = client.conn.tick(now)
        if code is None:
            return self._flush(client)
        if code == "slow":
            self.stats.slow_dropped += 1
            return self._drop(client, f"not reading its control link (a ping unanswered for {self.cfg.pong_timeout:g} s)",
                              code="slow", say=False)
        if client.conn.state is P.State.STREAMING:
            self.stats.timed_out += 1
            return self._drop(client, "client stopped answering", code="timeout")
        self.stats.handshake_timeouts += 1
        why = "handshake timeout"
        if self.behind > 0.5:  # the server's own loop is late: say so, not a handshake problem
            why += f" (the server is behind: overloaded, its loop {1000 * self.behind:.0f} ms late; retry shortly)"
        return self._drop(client, why, code="timeout")

    def lost(self, session: int, reason: str) -> list:
        client = self._clients.get(session)
        return self._drop(client, reason) if client is not None else []

    def slow(self, session: int, reason: str) -> list:
        client = self._clients.get(session)
        if client is None:
            return []
        self.stats.slow_dropped += 1
        return self._drop(client, reason, code="slow", say=False)

    def shutdown(self) -> list:
        out: list = []
        for client in list(self._clients.values()):
            out += self._drop(client, "server shutting down", code="shutdown")
        return out

    def _drop(self, client: Client, reason: str, *, code: str | None = None, say: bool = True) -> list:
        """Forget a client; with ``code``, tell it why (error, or bye for a shutdown) when ``say``."""
        if self._clients.pop(client.conn.session, None) is None:
            return []
        if not client.logged_in:
            self._unpend(client)
        else:
            self._logged -= 1
            n = self._logged_by_ip[client.peer] - 1
            if n:
                self._logged_by_ip[client.peer] = n
            else:
                del self._logged_by_ip[client.peer]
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

    def _unpend(self, client: Client) -> None:
        self._pending.pop(client.conn.session, None)

    # -- data links -----------------------------------------------------------------------------------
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
        if not self._tokens.take(now):
            self.stats.tokens_limited += 1
            return []
        self.stats.tokens_sent += 1
        return [SendDatagram(addr, token)]

    def targets(self, pid: int) -> tuple:
        """The proven data addresses of the streaming clients that follow performer ``pid``, rebuilt only
        when a client comes, goes or moves."""
        cached = self._targets.get(pid)
        if cached is None:
            cached = self._targets[pid] = tuple(
                c.conn.addr for c in self.streaming() if c.conn.addr is not None and self.follows(c, pid))
        return cached
