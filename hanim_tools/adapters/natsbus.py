"""Fan-out past one server on NATS (nats-py): an origin publishes, edges and direct subscribers read.

Subjects, for each performer ``P`` (``prefix`` default ``hanim``):

* ``hanim.P.frames``: every frame, the MUTUP data datagram unchanged (docs/protocol.md); its byte 5
  names the performer as the origin numbers them;
* ``hanim.P.events``: JSON: ``{"type": "layout", ...}`` (the welcome's layout, also every 2 s for
  late joiners), ``reset`` (``seq``, ``by``, ``kind``), ``reset_pending``, ``status``;
* ``hanim.P.layout``: request/reply: the layout now, for a subscriber that cannot wait 2 s;
* ``hanim.P.control``: request/reply to the origin: ``{"type": "reset", "kind", "by"}`` from an
  edge's or a direct subscriber's user; the origin's countdown decides, and the reset comes back on
  ``events``.

The origin keeps serving its own MUTUP clients. An edge is a MUTUP server without sensors whose
frames come from NATS (``layout="none"``): the same protocol, the same security, its own frame
numbering per performer; when its origin falls silent it marks every sensor stale, when NATS is
gone it tells its clients (``status``: upstream down) and goes on when NATS is back.
"""

from __future__ import annotations

import asyncio
import json
import logging
import ssl
from dataclasses import dataclass

import nats

from hanim_tools import jsonin
from hanim_tools.adapters import cancel_and_wait
from hanim_tools.adapters.nats_trust import Complaints, Signer
from hanim_tools.errors import HanimError, RemoteProtocolError
from hanim_tools.mutup import events as E
from hanim_tools.mutup.protocol import printable

__all__ = ["NatsOptions", "connect", "Publisher", "subjects", "fetch_layout", "parse_event"]

log = logging.getLogger(__name__)


class _QuietSslEof(logging.Filter):
    """asyncio warns "returning true from eof_received() has no effect when using ssl" when the
    NATS client's protocol meets the end of a TLS stream (a refused login's server hangs up): harmless,
    and nothing a user can act on; every other asyncio record passes."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not record.getMessage().startswith("returning true from eof_received()")


logging.getLogger("asyncio").addFilter(_QuietSslEof())

LAYOUT_EVERY = 2.0  # seconds between layout events (a late joiner's longest wait without a request)


def subjects(prefix: str, performer: str) -> dict[str, str]:
    base = f"{prefix}.{performer}"
    return {"frames": base + ".frames", "events": base + ".events", "layout": base + ".layout",
            "control": base + ".control"}


@dataclass
class NatsOptions:
    """How to reach and log in to NATS: every command that connects takes these (cli/common.py)."""

    servers: list[str]
    user: str | None = None
    password: str | None = None
    token: str | None = None
    nkey_seed: str | None = None  # path of an NKey seed file
    creds: str | None = None  # path of a .creds file (JWT + NKey)
    tls_ca: str | None = None
    tls_cert: str | None = None
    tls_key: str | None = None
    prefix: str = "hanim"
    name: str = "hanim-tools"
    key: bytes | None = None  # shared by an origin and its edges: what the origin publishes is signed

    def signer(self) -> Signer | None:
        return Signer(self.key) if self.key else None

    def tls(self) -> ssl.SSLContext | None:
        if not (self.tls_ca or self.tls_cert or any(s.startswith("tls://") for s in self.servers)):
            return None
        ctx = ssl.create_default_context(cafile=self.tls_ca) if self.tls_ca else ssl.create_default_context()
        if self.tls_cert:
            ctx.load_cert_chain(self.tls_cert, self.tls_key)
        return ctx

    def kwargs(self) -> dict:
        kw: dict = {"servers": self.servers, "name": self.name}
        for key, value in (("user", self.user), ("password", self.password), ("token", self.token),
                           ("nkeys_seed", self.nkey_seed), ("user_credentials", self.creds)):
            if value:
                kw[key] = value
        try:
            ctx = self.tls()
        except (OSError, ssl.SSLError) as exc:
            raise HanimError(f"NATS TLS: {exc}") from None
        if ctx is not None:
            kw["tls"] = ctx
        return kw


async def connect(opts: NatsOptions, *, watchers: list | None = None, on_down=None, on_up=None,
                  first_timeout: float = 5.0):
    """A NATS connection that reconnects forever (0.25 s apart); a first connection that fails, or a
    refused login, is one clear HanimError. ``watchers``: objects (an :class:`Edge`) whose ``nats_down()``
    and ``nats_up()`` are called as the connection goes and comes back; the list may be filled later."""
    watchers = watchers if watchers is not None else []

    async def disconnected():
        log.warning("NATS: disconnected")
        if on_down is not None:
            on_down()
        for w in list(watchers):
            w.nats_down()

    async def reconnected():
        log.info("NATS: reconnected to %s", nc.connected_url.netloc if nc.connected_url else "?")
        if on_up is not None:
            on_up()
        for w in list(watchers):
            w.nats_up()

    errors: list[str] = []

    async def error(exc):
        log.debug("NATS: %s", exc)
        errors.append(str(exc) or exc.__class__.__name__)
        del errors[:-4]

    nc = nats.NATS()
    refused = asyncio.Event()
    errors_seen = errors
    untrusted: list[str] = []

    async def error_or_refusal(exc):
        await error(exc)
        text = str(exc).lower()
        if isinstance(exc, ssl.SSLCertVerificationError) or "certificate verify failed" in text:
            untrusted.append(getattr(exc, "verify_message", None) or str(exc))
            refused.set()  # nor an untrusted certificate: it is the same one next time
        elif "authorization" in text or "authentication" in text:
            refused.set()  # retrying a refused login cannot help: say so at once

    task = asyncio.ensure_future(nc.connect(
        **opts.kwargs(), allow_reconnect=True, max_reconnect_attempts=-1, reconnect_time_wait=0.25,
        connect_timeout=2, ping_interval=1, max_outstanding_pings=2,
        disconnected_cb=disconnected, reconnected_cb=reconnected, error_cb=error_or_refusal))
    watch = asyncio.ensure_future(refused.wait())
    done, _ = await asyncio.wait({task, watch}, timeout=first_timeout, return_when=asyncio.FIRST_COMPLETED)
    watch.cancel()
    failure = None
    if task in done and task.exception() is None:
        return nc
    if task in done:
        failure = task.exception()
    else:
        task.cancel()
        try:
            await task
        except (asyncio.CancelledError, Exception):  # noqa: BLE001 - it is being given up
            pass
    try:
        await nc.close()
    except Exception:  # noqa: BLE001 - half-made: nothing more to close
        pass
    text = (str(failure) or failure.__class__.__name__) if failure is not None else (
        "no answer" if not refused.is_set() else "refused")
    if errors_seen:
        text = f"{text} ({errors_seen[-1]})"
    if untrusted:
        text = (f"its TLS certificate is not trusted ({untrusted[-1]}): give the CA that signed it "
                "(--nats-tls-ca)")
    elif "authorization" in text.lower() or refused.is_set():
        text = "authorization violation (user, password, token or NKey refused)"
    raise HanimError(f"cannot connect to NATS at {', '.join(opts.servers)}: {text}")


def _layout_json(layout: E.Layout) -> bytes:
    return json.dumps({"type": "layout", **layout.to_json()}, separators=(",", ":")).encode()


class Publisher:
    """The origin's side: a MUTUP server's frames and events onto NATS, and resets from NATS back.

    It is given the server's :class:`~hanim_tools.mutup.server.Feed` and listens through it; frames
    go into a queue that one task publishes, so the server's data path never waits on NATS. A full
    queue drops the oldest (counted): NATS being slow must not hold the sensors. Resets asked for on
    ``.control`` go to the feed, and the server's core decides, as for any client: at most one a
    performer per reset interval (the rest answered with the core's reason), and with a ``signer``
    only signed ones are passed on (what goes out is signed too).
    """

    def __init__(self, feed, nc, prefix: str = "hanim", queue_size: int = 4096, signer: Signer | None = None) -> None:
        self.nc = nc
        self.signer = signer
        self.refused = Complaints(log, "NATS control")
        self.prefix = prefix
        self._feed = feed
        self.roster = feed.roster
        self.subjects = {pid: subjects(prefix, name) for pid, name in self.roster.members}
        self._queue: asyncio.Queue = asyncio.Queue(maxsize=queue_size)
        self._tasks: list[asyncio.Task] = []
        self._subs: list = []
        self.published = 0
        self.dropped = 0
        self.errors = 0

    async def start(self) -> None:
        self._feed.listen(self)
        for pid, _ in self.roster.members:
            subj = self.subjects[pid]
            self._subs.append(await self.nc.subscribe(subj["layout"], cb=self._layout_request))
            self._subs.append(await self.nc.subscribe(subj["control"], cb=self._control(pid)))
        self._tasks.append(asyncio.ensure_future(self._publish_loop()))
        self._tasks.append(asyncio.ensure_future(self._layout_loop()))
        log.info("publishing to NATS: %s", ", ".join(f"{s['frames']}" for s in self.subjects.values()))

    async def close(self) -> None:
        self._feed.unlisten(self)
        await cancel_and_wait(*self._tasks)
        try:
            await self.nc.drain()
        except Exception:  # noqa: BLE001 - a NATS that is gone cannot be drained
            pass

    # -- the server's listener ---------------------------------------------------------------------
    def on_frames(self, frames, pid: int) -> None:
        subject = self.subjects[pid]["frames"]
        for f in frames:
            self._put(subject, f)

    def on_event(self, event: E.ResetNotice | E.ResetPending, pid: int) -> None:
        self._put(self.subjects[pid]["events"], json.dumps(event.to_json(), separators=(",", ":")).encode())

    def _put(self, subject: str, data: bytes) -> None:
        if self._queue.full():
            self._queue.get_nowait()
            self.dropped += 1
        self._queue.put_nowait((subject, data))

    # -- NATS ----------------------------------------------------------------------------------------
    async def _publish_loop(self) -> None:
        sign = self.signer
        while True:
            subject, data = await self._queue.get()
            try:
                await self.nc.publish(subject, data, headers=sign.headers(subject, data) if sign else None)
                self.published += 1
            except Exception as exc:  # noqa: BLE001 - NATS down: nats-py buffers up to its pending limit
                self.errors += 1
                if self.errors == 1 or self.errors % 1000 == 0:
                    log.warning("NATS: cannot publish (%s); %d frames lost so far", exc, self.errors)

    async def _layout_loop(self) -> None:
        while True:
            data = self._layout_bytes()
            for pid in self.roster.ids:
                self._put(self.subjects[pid]["events"], data)
            await asyncio.sleep(LAYOUT_EVERY)

    def _layout_bytes(self) -> bytes:
        return _layout_json(self._feed.layout())

    async def _layout_request(self, msg) -> None:
        if msg.reply:
            data = self._layout_bytes()
            await self.nc.publish(msg.reply, data, headers=self.signer.headers(msg.reply, data) if self.signer else None)

    def _control(self, pid: int):
        name = self.roster.name_of(pid)
        subject = self.subjects[pid]["control"]

        async def answer(msg, text: bytes) -> None:
            if msg.reply:
                await msg.respond(text)

        async def handle(msg) -> None:
            now = asyncio.get_running_loop().time()
            if self.signer is not None and not self.signer.verify(subject, msg.data, msg.headers):
                self.refused("unsigned or badly signed requests refused", now)
                return await answer(msg, b'{"ok":false,"error":"not signed with the origin\'s key"}')
            try:
                req = jsonin.loads(msg.data)
                kind, by = req.get("kind", "full"), printable(str(req.get("by", "nats")))[:E.MAX_NAME]
                if req.get("type") != "reset" or kind not in E.RESET_KINDS:
                    raise ValueError("expected {type: reset, kind: full|yaw|mounting}")
            except (ValueError, AttributeError, RecursionError, TypeError) as exc:
                return await answer(msg, json.dumps({"ok": False, "error": str(exc)[:200]}).encode())
            refused = self._feed.remote_reset(pid, kind, by)
            if refused:
                self.refused("requests over the rate refused", now, refused)
                return await answer(msg, json.dumps({"ok": False, "error": refused}).encode())
            log.info("%s reset of %s asked for over NATS by %s", kind, name, printable(by))
            if msg.reply:
                await msg.respond(b'{"ok":true}')

        return handle


def parse_event(data: bytes) -> dict | None:
    if len(data) > 65536:
        return None
    try:
        ev = jsonin.loads(data)
    except (ValueError, RecursionError):
        return None
    return ev if isinstance(ev, dict) and isinstance(ev.get("type"), str) else None


async def fetch_layout(nc, prefix: str, performer: str, timeout: float = 3.0, signer: Signer | None = None) -> E.Layout:
    """The origin's layout for ``performer``: asked for, else the next layout event (with a ``signer``,
    only a signed one)."""
    subj = subjects(prefix, performer)

    def trusted(msg) -> bool:
        return signer is None or signer.verify(msg.subject, msg.data, msg.headers)

    try:
        msg = await nc.request(subj["layout"], b"", timeout=1.0)
        if trusted(msg):
            return E.Layout.from_json(jsonin.loads(msg.data))
        log.warning("NATS: a layout reply for %s not signed with the origin's key: ignored", performer)
    except (RemoteProtocolError, ValueError, RecursionError, TypeError) as exc:
        raise HanimError(f"NATS: the layout of {performer} is not usable: {exc}") from None
    except Exception:  # noqa: BLE001 - no responder (yet): wait for the periodic event
        pass
    got: asyncio.Future = asyncio.get_running_loop().create_future()

    async def on(msg):
        ev = parse_event(msg.data)
        if ev and ev["type"] == "layout" and not got.done() and trusted(msg):
            got.set_result(ev)

    sub = await nc.subscribe(subj["events"], cb=on)
    try:
        async with asyncio.timeout(timeout):
            ev = await got
    except asyncio.TimeoutError:
        raise HanimError(f"NATS: no origin publishes performer {performer!r} under {prefix}.{performer} "
                         f"(no {'signed ' if signer else ''}layout within {timeout:g} s)") from None
    finally:
        await sub.unsubscribe()
    try:
        return E.Layout.from_json(ev)
    except RemoteProtocolError as exc:
        raise HanimError(f"NATS: the layout of {performer} is not usable: {exc}") from None
