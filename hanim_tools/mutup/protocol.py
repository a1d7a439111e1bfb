"""MUTUP's control link: framing, typed events and the two state machines (spec: docs/protocol.md).

Sans-I/O: nothing here touches a socket, an event loop or the clock. The
connections take bytes (and the current time, from the caller) and return
typed events; what they have to send is queued and taken with
:meth:`data_to_send`. The asyncio server and client are thin layers around
them, and the tests drive them directly.

Control messages are JSON objects, each preceded by its length as a
big-endian u16, at most :data:`MAX_CONTROL` bytes (the framing: :mod:`.framing`). A peer's violation raises
:class:`~hanim_tools.errors.RemoteProtocolError` (with the refusal code to
answer with) and leaves the state as it was; asking a state machine for a
transition its state does not allow raises
:class:`~hanim_tools.errors.LocalProtocolError`.

Protocol version 2 proves the data link's address the other way round from
version 1: the client probes from its UDP socket, the server answers that
address with a fresh token, and only a client that returns the token over
its TCP link gets frames there (no UDP reflection, see docs/security.md).
Version 3 names the performer in every reset notice, pushes the state of the
server's own source as an ``upstream`` message (no longer a status reply), and
carries the performers in every welcome.
"""

from __future__ import annotations

import enum
import hmac
import secrets
from dataclasses import dataclass

from hanim_tools.errors import LocalProtocolError, RemoteProtocolError
from hanim_tools.mutup import datagrams as D
from hanim_tools.mutup.config import ServerConfig
from hanim_tools.mutup.events import (
    MAX_NAME,
    MAX_PERFORMERS,
    PERFORMER_NAME,
    RESET_KINDS,
    AssignRequest,
    Bye,
    Hello,
    Layout,
    Pong,
    Proved,
    Ready,
    Refused,
    ResetNotice,
    ResetPending,
    ResetRequest,
    SensorPanel,
    ServerBye,
    ServerStatus,
    StatusReport,
    StatusRequest,
    Upstream,
    Welcome,
    is_port,
)
from hanim_tools.mutup.framing import (
    MAX_CONTROL,
    MAX_SERVER_CONTROL,
    ControlDecoder,
    auth_digest,
    encode_control,
    printable,
    shown,
    unprintable,
)

__all__ = [
    "VERSION", "MAX_CONTROL", "MAX_SERVER_CONTROL", "encode_control", "ControlDecoder", "auth_digest", "State", "Timeouts",
    "ServerConnection", "ClientConnection",
]

VERSION = 3
MAX_REASON = 512  # characters of an error's reason (what a peer sent is cut shorter still: shown())


# --------------------------------------------------------------------------
# Connection state machines


def encode_panel(rows: list[dict]) -> bytes:
    """A ``sensors`` message (the panel) on the wire, encoded once for all the clients it goes to."""
    return encode_control({"type": "sensors", "rows": rows}, MAX_SERVER_CONTROL)


class State(enum.Enum):
    CHALLENGED = "challenged"  # server sent its challenge, awaits hello
    HELLO_SENT = "hello_sent"  # client sent hello, awaits welcome
    WELCOMED = "welcomed"  # session set up; the client must prove its UDP address
    STREAMING = "streaming"  # frames flow
    CLOSED = "closed"


_SERVER_TRANSITIONS = {
    (State.CHALLENGED, "hello"): State.WELCOMED,
    (State.WELCOMED, "proved"): State.STREAMING,
}
_CLIENT_TRANSITIONS = {
    (State.CHALLENGED, "hello"): State.HELLO_SENT,
    (State.HELLO_SENT, "welcome"): State.WELCOMED,
    (State.WELCOMED, "ready"): State.STREAMING,
}


@dataclass(frozen=True)
class Timeouts:
    """Server-side deadlines of one control link, seconds; the defaults are the server's
    (:class:`~.config.ServerConfig`, where every default of the server is set)."""

    login: float = ServerConfig.login_timeout  # challenge to hello: the pre-login pool's deadline
    handshake: float = ServerConfig.handshake_timeout  # challenge to streaming
    keepalive: float = ServerConfig.keepalive  # a ping this often while streaming
    pong: float = ServerConfig.pong_timeout  # a ping unanswered this long: the client does not read (dropped)
    client: float = ServerConfig.client_timeout  # silence (TCP and UDP) after which the client is dropped
    token_interval: float = 0.25  # at most one token datagram per this interval and session


class _Connection:
    _table: dict = {}
    _sends = MAX_CONTROL  # the longest message this side sends; the peer's decoder takes as much
    _takes = MAX_CONTROL

    def __init__(self) -> None:
        self.state = State.CHALLENGED
        self._out = bytearray()
        self._decoder = ControlDecoder(self._takes)

    def _go(self, trigger: str) -> None:
        nxt = self._table.get((self.state, trigger))
        if nxt is None:
            raise LocalProtocolError(f"{trigger!r} is not allowed in state {self.state.value}")
        self.state = nxt

    def _send(self, msg: dict) -> None:
        if self.state is not State.CLOSED:
            self._out += encode_control(msg, self._sends)

    def data_to_send(self) -> bytes:
        out = bytes(self._out)
        self._out.clear()
        return out

    def close(self) -> None:
        self.state = State.CLOSED


class ServerConnection(_Connection):
    """The server's side of one client's control link.

    Created when the TCP connection is accepted; it queues the challenge at
    once. :meth:`receive` takes bytes and returns events; a violation raises
    :class:`RemoteProtocolError` (the owner answers with :meth:`error` and
    closes) and leaves the state as it was. :meth:`probe` answers a UDP probe
    with a token datagram for its source address; :meth:`tick` sends pings
    and says when the link has timed out; :meth:`next_deadline` says when to
    call it next.
    """

    _table = _SERVER_TRANSITIONS
    _sends = MAX_SERVER_CONTROL

    def __init__(self, *, secret: bytes | None, now: float, session: int = 0, nonce: str | None = None,
                 timeouts: Timeouts | None = None) -> None:
        super().__init__()
        self.secret = secret
        self.session = session
        self.timeouts = timeouts or Timeouts()
        self.nonce = nonce or secrets.token_hex(16)
        self.probe_key = secrets.token_bytes(D.KEY_SIZE)
        self.created = now
        self.last_heard = now
        self.last_ping = now
        self.awaiting: float | None = None  # when the oldest ping not answered yet went out
        self.name = ""
        self.addr: tuple | None = None  # the proven data address
        self._token: bytes | None = None
        self._token_addr: tuple | None = None
        self._token_sent = -float("inf")
        self._send({"type": "challenge", "version": VERSION, "nonce": self.nonce, "auth": secret is not None})

    def receive(self, data: bytes, now: float) -> list:
        if self.state is State.CLOSED:
            return []
        events = []
        for msg in self._decoder.feed(data):
            self.last_heard = now
            was = self.state
            ev = self._handle(msg)
            if ev is not None:
                events.append(ev)
            if was is not State.STREAMING and self.state is State.STREAMING:
                self.last_ping = now  # the pings start with the stream
        return events

    def _handle(self, msg: dict):
        kind = msg["type"]
        if kind == "hello":
            if self.state is not State.CHALLENGED:
                raise RemoteProtocolError("hello after the handshake")
            version = msg.get("version")
            if version != VERSION:
                raise RemoteProtocolError(f"protocol version {shown(version)} is not supported; this server speaks "
                                          f"version {VERSION} (update the client)", code="version")
            name = msg.get("name", "")
            if not isinstance(name, str) or len(name) > MAX_NAME:
                raise RemoteProtocolError(f"client name must be a string of at most {MAX_NAME} characters")
            if unprintable(name):  # a name goes into log lines: no forged lines, no hidden text
                raise RemoteProtocolError(f"client name {shown(name)} holds control characters")
            if self.secret is not None:
                auth = msg.get("auth")
                want = auth_digest(self.secret, self.nonce, name)
                if not isinstance(auth, str) or not auth.isascii() or not hmac.compare_digest(auth, want):
                    raise RemoteProtocolError("authentication failed", code="auth")
            perf = msg.get("performers")
            if perf is not None and (not isinstance(perf, list) or not 0 < len(perf) <= MAX_PERFORMERS
                                     or not all(isinstance(p, str) and PERFORMER_NAME.match(p) for p in perf)):
                raise RemoteProtocolError("hello's performers must list performer names")
            self._go("hello")
            self.name = name
            return Hello(name, tuple(perf) if perf is not None else None)
        if self.state is State.CHALLENGED:
            raise RemoteProtocolError(f"{shown(kind)} before hello")
        if kind == "prove":
            return self._prove(msg.get("token"))
        if kind == "status":
            return StatusRequest()
        if kind == "reset":
            what, who = msg.get("kind", "full"), msg.get("performer", "")
            if what not in RESET_KINDS:
                raise RemoteProtocolError(f"reset kind {shown(what)} is not one of {', '.join(RESET_KINDS)}")
            if not isinstance(who, str) or (who and not PERFORMER_NAME.match(who)):
                raise RemoteProtocolError("reset's performer must be a performer name")
            return ResetRequest(what, who)
        if kind == "assign":
            tracker, joint = msg.get("tracker"), msg.get("joint", "")
            if not isinstance(tracker, str) or not 0 < len(tracker) <= MAX_NAME or not isinstance(joint, str) \
                    or len(joint) > MAX_NAME:
                raise RemoteProtocolError("assign needs a tracker id and a joint name")
            return AssignRequest(tracker, joint)
        if kind == "bye":
            return Bye(str(msg.get("reason", ""))[:200])
        if kind == "pong":
            self.awaiting = None
            return Pong()
        raise RemoteProtocolError(f"unknown control message {shown(kind)}")

    def _prove(self, token) -> Proved | None:
        if not isinstance(token, str) or len(token) != 2 * D.KEY_SIZE:
            raise RemoteProtocolError("prove needs the token as hex")
        if self._token is None or not hmac.compare_digest(token.encode("ascii", "replace"),
                                                          self._token.hex().encode()):
            return None  # a token overtaken by a newer one: the client will prove again
        addr = self._token_addr
        self._token = self._token_addr = None
        first = self.state is State.WELCOMED
        if first:
            self._go("proved")
            self._send({"type": "ready"})
        self.addr = addr
        return Proved(addr, first)

    # -- what the server sends -------------------------------------------------
    def welcome(self, udp_port: int, layout: Layout) -> None:
        if self.state is not State.WELCOMED:
            raise LocalProtocolError(f"welcome is not allowed in state {self.state.value}")
        self._send({"type": "welcome", "session": self.session, "probe": self.probe_key.hex(),
                    "udp_port": udp_port, **layout.to_json()})

    def probe(self, key: bytes, addr: tuple, now: float) -> bytes | None:
        """A UDP probe for this session came from ``addr``: the token datagram to send there, if any.

        A probe from the proven address only keeps the link alive. One from
        any other address gets a fresh token (at most one per
        ``token_interval``), which proves nothing until it comes back over TCP.
        """
        if self.state not in (State.WELCOMED, State.STREAMING) or not hmac.compare_digest(key, self.probe_key):
            return None
        self.last_heard = now
        if addr == self.addr:
            return None
        if now - self._token_sent < self.timeouts.token_interval:
            return None
        self._token_sent = now
        self._token = secrets.token_bytes(D.KEY_SIZE)
        self._token_addr = addr
        return D.encode_token(self.session, self._token)

    def ping(self, now: float) -> None:
        self.last_ping = now
        if self.awaiting is None:
            self.awaiting = now
        self._send({"type": "ping", "t": round(now, 3)})

    def status(self, data: dict) -> None:
        """The reply to a status request."""
        self._send({"type": "status", **data})

    def upstream(self, up: Upstream) -> None:
        """Push the state of where the server's frames come from."""
        if self.state is State.STREAMING:
            self._send({"type": "upstream", "state": up.state, "reason": up.reason})

    def reset(self, notice: ResetNotice) -> None:
        if self.state in (State.WELCOMED, State.STREAMING):
            self._send(notice.to_json())

    def reset_pending(self, p: ResetPending) -> None:
        if self.state in (State.WELCOMED, State.STREAMING):
            self._send(p.to_json())

    def panel(self, rows: list[dict]) -> None:
        self.panel_encoded(encode_panel(rows))

    def panel_encoded(self, data: bytes) -> None:
        """The panel as :func:`encode_panel` made it (once, for every client it goes to)."""
        if self.state is State.STREAMING:
            self._out += data

    def error(self, code: str, reason: str) -> None:
        self._send({"type": "error", "code": code, "reason": reason[:MAX_REASON]})
        self.close()

    def bye(self, reason: str) -> None:
        self._send({"type": "bye", "reason": reason[:MAX_REASON]})
        self.close()

    # -- time ----------------------------------------------------------------
    def next_deadline(self) -> float:
        """The next time :meth:`tick` has something to do (monotonic seconds of the caller's clock)."""
        t = self.timeouts
        if self.state is State.CHALLENGED:
            return self.created + min(t.login, t.handshake)
        if self.state is not State.STREAMING:
            return self.created + t.handshake
        when = min(self.last_ping + t.keepalive, self.last_heard + t.client)
        return when if self.awaiting is None else min(when, self.awaiting + t.pong)

    def tick(self, now: float) -> str | None:
        """Send a ping when due; the refusal code when the link has timed out ('timeout': silent; 'slow': a
        ping unanswered, so it does not read what it is sent), else None."""
        t = self.timeouts
        if self.state is State.CLOSED:
            return None
        if self.state is not State.STREAMING:
            return "timeout" if now >= self.next_deadline() else None
        if now >= self.last_heard + t.client:
            return "timeout"
        if self.awaiting is not None and now >= self.awaiting + t.pong:
            return "slow"  # it sends (requests, probes) but does not read: what it is sent piles up
        if now >= self.last_ping + t.keepalive:
            self.ping(now)
        return None


class ClientConnection(_Connection):
    """The client's side of the control link; it waits for the server's challenge."""

    _table = _CLIENT_TRANSITIONS
    _takes = MAX_SERVER_CONTROL

    def __init__(self, *, name: str, secret: bytes | None = None, performers: list[str] | None = None) -> None:
        super().__init__()
        self.name = name
        self.performers = list(performers) if performers else None
        self.secret = secret
        self.session: int | None = None
        self.probe_key: bytes | None = None
        self.layout: Layout | None = None
        self._challenged = False

    def receive(self, data: bytes) -> list:
        events = []
        for msg in self._decoder.feed(data):
            ev = self._handle(msg)
            if ev is not None:
                events.append(ev)
        return events

    def _handle(self, msg: dict):
        kind = msg["type"]
        if kind == "challenge" and not self._challenged:
            self._challenged = True
            if msg.get("version") != VERSION:
                raise RemoteProtocolError(f"the server speaks protocol {shown(msg.get('version'))}, this client "
                                          f"{VERSION}", code="version")
            if msg.get("auth") and self.secret is None:
                raise RemoteProtocolError("the server requires a shared secret (--secret)", code="auth")
            hello = {"type": "hello", "version": VERSION, "name": self.name}
            if self.performers:
                hello["performers"] = self.performers
            if self.secret is not None:
                hello["auth"] = auth_digest(self.secret, str(msg.get("nonce", "")), self.name)
            self._go("hello")
            self._send(hello)
            return None
        if kind == "welcome":
            if self.state is not State.HELLO_SENT:
                raise RemoteProtocolError(f"welcome in state {self.state.value}")
            session, port = msg.get("session"), msg.get("udp_port")
            if type(session) is not int or not 0 <= session < 1 << 32:
                raise RemoteProtocolError(f"welcome's session {shown(session)} is not a session number")
            if not is_port(port):
                raise RemoteProtocolError(f"welcome's udp_port {shown(port)} is not a port number")
            try:
                key = bytes.fromhex(msg.get("probe"))
            except (TypeError, ValueError):
                key = b""
            if len(key) != D.KEY_SIZE:
                raise RemoteProtocolError("welcome without a valid probe key")
            layout = Layout.from_json(msg)
            self._go("welcome")
            self.session, self.probe_key, self.layout = session, key, layout
            return Welcome(session, port, layout)
        if kind == "ready":
            if self.state is not State.WELCOMED:
                raise RemoteProtocolError(f"ready in state {self.state.value}")
            self._go("ready")
            return Ready()
        if kind == "ping":
            self._send({"type": "pong"})
            return None
        if kind == "error" or kind == "busy":
            return Refused(printable(str(msg.get("code", "busy" if kind == "busy" else "protocol"))[:32]),
                           printable(str(msg.get("reason", ""))[:MAX_REASON]))
        if kind == "bye":
            return ServerBye(printable(str(msg.get("reason", ""))[:MAX_REASON]))
        if kind == "status":
            return StatusReport(ServerStatus.from_json(msg))
        if kind == "upstream":
            state = msg.get("state")
            if state not in ("connected", "down"):
                raise RemoteProtocolError(f"upstream state {shown(state)} is neither connected nor down")
            return Upstream(state, str(msg.get("reason", ""))[:200])
        if kind == "reset":
            notice = ResetNotice.from_json(msg)
            if notice is None:
                raise RemoteProtocolError("malformed reset message")
            return notice
        if kind == "sensors":
            return SensorPanel.from_json(msg.get("rows"))
        if kind == "reset_pending":
            pending = ResetPending.from_json(msg)
            if pending is None:
                raise RemoteProtocolError("malformed reset_pending message")
            return pending
        raise RemoteProtocolError(f"unknown control message {shown(kind)}")

    # -- what the client sends ------------------------------------------------
    def probe_datagram(self) -> bytes:
        if self.probe_key is None or self.session is None:
            raise LocalProtocolError("no probe before the welcome")
        return D.encode_probe(self.session, self.probe_key)

    def token(self, data: bytes) -> bool:
        """A datagram arrived on the data socket; if it is our token, prove it over TCP."""
        tok = D.decode_token(data)
        if tok is None or tok[0] != self.session or self.state not in (State.WELCOMED, State.STREAMING):
            return False
        self._send({"type": "prove", "token": tok[1].hex()})
        return True

    def request_status(self) -> None:
        self._send({"type": "status"})

    def request_reset(self, kind: str = "full", performer: str = "") -> None:
        if kind not in RESET_KINDS:
            raise LocalProtocolError(f"reset kind {kind!r} is not one of {', '.join(RESET_KINDS)}")
        msg = {"type": "reset", "kind": kind}
        if performer:
            msg["performer"] = performer
        self._send(msg)

    def request_assign(self, tracker: str, joint: str) -> None:
        self._send({"type": "assign", "tracker": tracker, "joint": joint})

    def bye(self, reason: str = "client closing") -> None:
        self._send({"type": "bye", "reason": reason})
        self.close()
