"""The server's control links: admission, the pre-login pool, login, the per-client read loop, drops;
and the sockets' plumbing (which sources may send sensor data, UDP sockets).

A mixin of :class:`~hanim_tools.mutup.server.MutupServer`: it uses the server's ``cfg``, ``clients``,
``stats``, ``timeouts`` and ``_event``; split out to keep each module one concern.
"""

from __future__ import annotations

import asyncio
import ipaddress
import logging
import socket
import time

from hanim_tools.errors import HanimError, ProtocolError
from hanim_tools.mutup import protocol as P

__all__ = ["ControlLinks", "SourceFilter"]

log = logging.getLogger(__name__)


class _Client:
    __slots__ = ("conn", "writer", "peer", "task", "logged_in", "last_reset", "resets_dropped", "last_assign",
                 "performers")

    def __init__(self, conn: P.ServerConnection, writer: asyncio.StreamWriter, peer: str) -> None:
        self.conn = conn
        self.writer = writer
        self.peer = peer
        self.task: asyncio.Task | None = None
        self.logged_in = False
        self.last_reset = -float("inf")
        self.resets_dropped = 0
        self.last_assign = -float("inf")
        self.performers: set[int] | None = None  # the performers it follows (None: all)



class ControlLinks:
    def _write(self, client: _Client) -> bool:
        """Queue what the connection has to send; False (and the client dropped) if it does not read."""
        data = client.conn.data_to_send()
        w = client.writer
        if data and not w.is_closing():
            w.write(data)
            if w.transport.get_write_buffer_size() > self.cfg.max_write_buffer:
                self.stats.slow_dropped += 1
                self._drop(client, "not reading its control link", code="slow", say=False)
                return False
        return True

    def _drop(self, client: _Client, reason: str, *, code: str | None = None, say: bool = True) -> None:
        """Forget a client; with ``code``, tell it why (error, or bye for a shutdown) when ``say``."""
        if self.clients.pop(client.conn.session, None) is None:
            return
        if not client.logged_in:
            self._unpend(client)
        self._target_cache = {}
        if say and code is not None and client.conn.state is not P.State.CLOSED:
            if code == "shutdown":
                client.conn.bye(reason)
            else:
                client.conn.error(code, reason)
            data = client.conn.data_to_send()
            if data and not client.writer.is_closing():
                client.writer.write(data)
        client.conn.close()
        try:
            client.writer.close()
        except (OSError, RuntimeError):
            pass
        if client.task is not None and client.task is not asyncio.current_task():
            client.task.cancel()
        log.info("client %d (%s) left: %s", client.conn.session, client.peer, reason)

    def _unpend(self, client: _Client) -> None:
        n = self._pending_by_ip.get(client.peer, 0) - 1
        if n > 0:
            self._pending_by_ip[client.peer] = n
        else:
            self._pending_by_ip.pop(client.peer, None)

    def _admit(self, writer: asyncio.StreamWriter, ip: str) -> _Client | None:
        """A new connection joins the pre-login pool, or is refused (per-address cap).

        A full pool makes room by dropping its oldest member: an attacker must
        then open connections faster than a real client logs in to keep it out.
        """
        cfg = self.cfg
        if self._pending_by_ip.get(ip, 0) >= cfg.pending_per_address:
            self.stats.busy += 1
            writer.write(P.encode_control({"type": "error", "code": "busy",
                                           "reason": f"too many connections logging in from {ip}"}))
            writer.close()
            return None
        pending = [c for c in self.clients.values() if not c.logged_in]
        if len(pending) >= cfg.max_pending:
            oldest = min(pending, key=lambda c: c.conn.created)
            self.stats.pending_evicted += 1
            self._drop(oldest, "pre-login pool full; oldest dropped", code="busy")
        self._sessions = (self._sessions + 1) & 0xFFFFFFFF or 1
        conn = P.ServerConnection(secret=cfg.secret, now=time.monotonic(), session=self._sessions,
                                  timeouts=self.timeouts)
        client = _Client(conn, writer, ip)
        self.clients[conn.session] = client
        self._pending_by_ip[ip] = self._pending_by_ip.get(ip, 0) + 1
        self.stats.clients_total += 1
        return client

    def _login(self, client: _Client, name: str) -> None:
        """Hello accepted: move from the pre-login pool to the clients, if there is room."""
        cfg = self.cfg
        ip = client.peer
        self._unpend(client)
        client.logged_in = True
        logged = [c for c in self.clients.values() if c.logged_in and c is not client]
        if len(logged) >= cfg.max_clients:
            reason = f"the server is full ({cfg.max_clients} clients)"
        elif sum(1 for c in logged if c.peer == ip) >= cfg.per_address:
            reason = f"too many clients from {ip} (limit {cfg.per_address})"
        else:
            client.conn.welcome(self.ports[1], self.layout())
            log.info("client %d (%s, %s) joined", client.conn.session, name, ip)
            return
        self.stats.busy += 1
        self._drop(client, reason, code="busy")

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        peer = writer.get_extra_info("peername")
        client = self._admit(writer, peer[0] if peer else "?")
        if client is None:
            return
        client.task = asyncio.current_task()
        conn = client.conn
        cfg = self.cfg
        try:
            self._write(client)
            while conn.session in self.clients:
                now = time.monotonic()
                try:
                    data = await asyncio.wait_for(reader.read(4096), max(0.01, conn.next_deadline() - now))
                except asyncio.TimeoutError:
                    data = None
                now = time.monotonic()
                if data is None:
                    code = conn.tick(now)
                    if code is not None:
                        if conn.state is P.State.STREAMING:
                            self.stats.timed_out += 1
                            self._drop(client, "client stopped answering", code="timeout")
                        else:
                            self.stats.handshake_timeouts += 1
                            self._drop(client, "handshake timeout", code="timeout")
                        break
                elif not data:
                    self._drop(client, "connection closed")
                    break
                else:
                    try:
                        events = conn.receive(data, now)
                    except ProtocolError as exc:
                        self.stats.protocol_errors += 1
                        self._drop(client, str(exc), code=exc.code)
                        break
                    for ev in events:
                        self._event(client, ev, now)
                if conn.session not in self.clients or not self._write(client):
                    break
                await asyncio.wait_for(writer.drain(), cfg.write_timeout)
        except asyncio.TimeoutError:
            self.stats.slow_dropped += 1
            self._drop(client, "its control link did not drain in time", code="slow", say=False)
        except (ConnectionError, OSError) as exc:
            self._drop(client, f"connection lost ({exc.__class__.__name__})")
        except asyncio.CancelledError:
            # Dropped from elsewhere, or shutting down: end quietly (asyncio's stream
            # server logs a cancelled handler as an error).
            self._drop(client, "server shutting down", code="shutdown")
        finally:
            self._drop(client, "connection ended")



class SourceFilter:
    """The addresses sensor (and tracker) datagrams may come from: addresses or networks ("10.0.0.0/24")."""

    def __init__(self, specs) -> None:
        self.specs = tuple(specs)
        try:
            self.nets = [ipaddress.ip_network(s, strict=False) for s in self.specs]
        except ValueError as exc:
            raise HanimError(f"sensor source: {exc}") from None
        self._cache: dict[str, bool] = {}

    def __contains__(self, host: str) -> bool:
        hit = self._cache.get(host)
        if hit is None:
            try:
                ip = ipaddress.ip_address(host.split("%", 1)[0])
                hit = any(ip in net for net in self.nets)
            except ValueError:
                hit = False
            if len(self._cache) > 4096:  # a spoofing flood cannot grow it
                self._cache.clear()
            self._cache[host] = hit
        return hit

    def __iter__(self):
        return iter(self.specs)


def _udp_socket(host: str, port: int, buf_opt: int, size: int) -> socket.socket:
    sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, buf_opt, size)
        sock.bind((host, port))
    except OSError:
        sock.close()
        raise
    sock.setblocking(False)
    return sock
