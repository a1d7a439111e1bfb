"""What reads from NATS: an edge (a MUTUP server's source, fed by an origin's subjects) and a direct
subscriber (a performer's frames straight from NATS, with a MutupClient's interface).

Neither takes anything on trust (NATS without permissions lets anyone publish anywhere): a frame is a
frame of the layout and the performer they serve, not older than the last by more than a second, or
nothing; events are parsed with the control link's bounds, resets and countdowns relayed at most two
a second per performer and a reset once; with the origin's key (``NatsOptions.key``) only what the
origin signed is taken (:mod:`.nats_trust`). Whatever arrives, the reader survives it with one log
line per kind per 10 s. docs/scaling.md says what NATS permissions must still guard.
"""

from __future__ import annotations

import asyncio
import collections
import json
import logging
import time


from hanim_tools import jsonin
from hanim_tools.adapters import cancel_and_wait
from hanim_tools.adapters.nats_trust import Complaints, Signer
from hanim_tools.adapters.natsbus import NatsOptions, connect, fetch_layout, parse_event, subjects
from hanim_tools.errors import RemoteProtocolError
from hanim_tools.mutup import datagrams as D
from hanim_tools.mutup import events as E
from hanim_tools.mutup.client import FrameSource
from hanim_tools.mutup.limits import TokenBucket

__all__ = ["Edge", "NatsClient"]

log = logging.getLogger(__name__)


RELAYED = 256  # the origin's frame numbers an edge remembers, to place a reset told after its frames


def frames_since(relayed, seq: int) -> int:
    """How many of the last frames relayed (the origin's numbers, in order; None for the edge's own
    stale copies) are the origin's frame ``seq`` and the ones after it: the run at the end at or past
    ``seq`` (32-bit numbers; an origin that restarted numbers again from 1, which ends the run)."""
    n = counted = 0
    for s in reversed(relayed):
        if s is not None and (s - seq) & 0xFFFFFFFF >= 0x80000000:
            break
        n += 1
        if s is not None:
            counted = n  # a stale copy counts only when a frame of the run came before it
    return counted


class Edge:
    """The source of a MUTUP server fed from NATS: it serves its own clients what an origin publishes.

    The server is made with ``layout="none"`` and the performers asked for (their layouts fetched
    from the origin). The server numbers each performer's frames anew, so an origin's restart is not
    a jump back for its clients; when no frame came for ``stale_after`` the edge sends the last one
    every 0.1 s with every sensor marked stale, until the origin is back. Resets are the origin's:
    a client's request goes to it over NATS, and its resets and countdowns come back on ``.events``.
    """

    decides_resets = True

    def __init__(self, nc, performers: list[str], prefix: str = "hanim", watchers: list | None = None, *,
                 origin_ids: dict[str, int] | None = None, signer: Signer | None = None) -> None:
        self.nc = nc
        self.signer = signer
        self.origin_ids = dict(origin_ids or {})  # each performer's id at the origin (byte 5 of its frames)
        self.complain = Complaints(log, "edge")
        if watchers is not None:
            watchers.append(self)  # told when NATS goes and comes back (connect's watchers)
        self.prefix = prefix
        self.names = performers
        self.subjects = {name: subjects(prefix, name) for name in performers}
        self._feed = None
        self._n = 0
        self._stale_after = 0.2
        self._last: dict[int, bytes] = {}
        self._heard: dict[int, float] = {}
        self._relayed: dict[int, collections.deque] = {}  # the origin's numbers of the frames relayed lately
        self._subs: list = []
        self._task: asyncio.Task | None = None
        self.frames = 0
        self.bad = 0
        self.stale_frames = 0

    async def start(self, feed) -> None:
        self._feed = feed
        self._n = feed.config.n_sensors
        self._stale_after = feed.config.stale_after
        for pid, name in feed.roster.members:
            subj = self.subjects[name]
            self._heard[pid] = -float("inf")
            self._subs.append(await self.nc.subscribe(subj["frames"], cb=self._frames(pid)))
            self._subs.append(await self.nc.subscribe(subj["events"], cb=self._events(pid)))
        self._task = asyncio.ensure_future(self._watch())
        log.info("edge: serving %s from NATS", ", ".join(s["frames"] for s in self.subjects.values()))

    async def close(self) -> None:
        await cancel_and_wait(self._task)
        try:
            await self.nc.close()
        except Exception:  # noqa: BLE001
            pass

    def nats_down(self) -> None:
        if self._feed is not None:
            self._feed.upstream("down", "the edge lost its NATS connection; reconnecting")

    def nats_up(self) -> None:
        if self._feed is not None:
            self._feed.upstream("connected", "")

    def _refuse(self, what: str, now: float, detail: str = "") -> None:
        self.bad += 1
        self.complain(what, now, detail)

    def _frames(self, pid: int):
        name = self._feed.roster.name_of(pid)
        subject, expect = self.subjects[name]["frames"], self.origin_ids.get(name)
        newest = [0, -float("inf")]  # the last frame's timestamp (µs), and when it came

        async def on(msg) -> None:
            now = time.monotonic()
            try:
                why = self._frame(pid, subject, expect, newest, msg, now)
            except Exception as exc:  # noqa: BLE001 - nothing from NATS may end the edge
                why = f"a message that broke the reader ({exc.__class__.__name__})"
            if why:
                self._refuse(why, now)

        return on

    def _frame(self, pid: int, subject: str, expect: int | None, newest: list, msg, now: float) -> str:
        """Take one frame from NATS; what was wrong with it, or ''."""
        data = msg.data
        if self.signer is not None and not self.signer.verify(subject, data, msg.headers):
            return "frames not signed with the origin's key refused"
        try:
            f = D.decode_frame(data, self._n)  # what goes to the clients is a frame of a body, or nothing
        except RemoteProtocolError:
            return "malformed frames refused"
        if f.local is None:
            return "frames without a pose refused"
        if expect is not None and f.performer != expect:
            return f"frames naming another performer than the origin's {expect} refused"
        if f.timestamp_us < newest[0] - 1_000_000 and now - newest[1] < 2.0:
            return "frames older than the last by more than 1 s refused (replayed?)"
        newest[:] = [max(newest[0], f.timestamp_us), now]
        self._heard[pid] = now
        self._last[pid] = data
        self._feed.frames(pid, [data], renumber=True)  # the origin's timestamp kept
        self._relayed.setdefault(pid, collections.deque(maxlen=RELAYED)).append(f.seq)
        self.frames += 1
        return ""

    def _events(self, pid: int):
        name = self._feed.roster.name_of(pid)
        subject = self.subjects[name]["events"]
        resets, countdowns, last = TokenBucket(2.0, 4.0), TokenBucket(2.0, 4.0), [None]

        async def on(msg) -> None:
            now = time.monotonic()
            try:
                why = take(msg, now)
            except Exception as exc:  # noqa: BLE001 - nothing from NATS may end the edge
                why = f"a message that broke the reader ({exc.__class__.__name__})"
            if why:
                self._refuse(why, now)

        def take(msg, now: float) -> str:
            if self.signer is not None and not self.signer.verify(subject, msg.data, msg.headers):
                return "events not signed with the origin's key refused"
            ev = parse_event(msg.data)
            if ev is None:
                return "malformed events refused"
            kind = ev["type"]
            if kind == "reset":
                notice = E.ResetNotice.from_json(ev)
                if notice is None:
                    return "malformed reset events refused"
                if (notice.seq, notice.kind) == last[0]:
                    return ""  # told again: taken once
                if not resets.take(now):
                    return "resets over two a second not relayed"
                last[0] = (notice.seq, notice.kind)
                # The origin's frame number, in the edge's: the edge renumbers, and the frames from the
                # origin's reset on may have come before the event that tells it (two subjects, no order
                # between them): the reset is placed at the first of them, else at the edge's next frame.
                behind = frames_since(self._relayed.get(pid, ()), notice.seq)
                self._feed.relay_reset(pid, notice.kind, notice.by, behind)
            elif kind == "reset_pending":
                pending = E.ResetPending.from_json(ev)
                if pending is None:
                    return "malformed countdown events refused"
                if not countdowns.take(now):
                    return "countdowns over two a second not relayed"
                self._feed.relay_pending(pid, pending)
            return ""

        return on

    async def _watch(self) -> None:
        while True:
            await asyncio.sleep(0.1)
            now = time.monotonic()
            for pid, heard in self._heard.items():
                last = self._last.get(pid)
                if last is None or now - heard <= self._stale_after:
                    continue
                stale = D.restamp(D.with_status(last, D.STATUS_STALE), 0, time.time_ns() // 1000)
                self._feed.frames(pid, [stale], renumber=True)
                self._relayed.setdefault(pid, collections.deque(maxlen=RELAYED)).append(None)
                self.stale_frames += 1

    def reset(self, pid: int, kind: str, by: str) -> None:
        """A reset asked for by one of this edge's clients goes to the origin, whose countdown decides."""
        asyncio.ensure_future(self._request_reset(pid, kind, by))

    async def _request_reset(self, pid: int, kind: str, by: str) -> None:
        name = self._feed.roster.name_of(pid)
        await _ask_reset(self.nc, self.subjects[name]["control"], kind, by, self.signer, f"edge: reset of {name}")


async def _ask_reset(nc, subject: str, kind: str, by: str, signer: Signer | None, what: str) -> None:
    """A reset request to the origin (signed with its key, if there is one); a refusal is logged."""
    data = json.dumps({"type": "reset", "kind": kind, "by": by}).encode()
    try:
        reply = await nc.request(subject, data, timeout=1.0, headers=signer.headers(subject, data) if signer else None)
        answer = jsonin.loads(reply.data) if 0 < len(reply.data) < 4096 else None
        if isinstance(answer, dict) and answer.get("ok") is False:
            log.warning("%s refused by the origin: %s", what, str(answer.get("error", ""))[:200])
    except Exception as exc:  # noqa: BLE001 - the origin is away: say so, do not fail the client
        log.warning("%s not passed to the origin: %s", what, exc)


class NatsClient(FrameSource):
    """A direct subscriber: frames of one performer straight from NATS, a
    :class:`~hanim_tools.mutup.client.FrameSource` as a MUTUP client is."""

    def __init__(self, opts: NatsOptions, performer: str) -> None:
        self.opts = opts
        self.performer = performer
        self.performers = [performer]
        self.subjects = subjects(opts.prefix, performer)
        self.layout: E.Layout | None = None
        self.receiver = D.FrameReceiver()
        self.connected = asyncio.Event()
        self.panel = None
        self.upstream = E.Upstream("connected")
        self.multicast_joined = False
        self.last_refusal = ""
        self._queue: asyncio.Queue = asyncio.Queue(maxsize=256)
        self._resets: list[E.ResetNotice] = []
        self._pending: list[E.ResetPending] = []
        self._pid = 0
        self._last_seq = 0
        self.nc = None
        self.signer = opts.signer()
        self.complain = Complaints(log, "NATS")

    @property
    def where(self) -> str:
        return ", ".join(self.opts.servers)

    async def start(self) -> None:
        self.nc = await connect(self.opts, on_down=self.connected.clear, on_up=self.connected.set)
        self.layout = await fetch_layout(self.nc, self.opts.prefix, self.performer, signer=self.signer)
        self._pid = self.layout.roster.id_of(self.performer) or 0
        self.receiver = D.FrameReceiver(self.layout.sensors)
        await self.nc.subscribe(self.subjects["frames"], cb=self._on_frame)
        await self.nc.subscribe(self.subjects["events"], cb=self._on_event)
        self.connected.set()

    async def _on_frame(self, msg) -> None:
        await self._guarded(self._frame, msg)

    async def _on_event(self, msg) -> None:
        await self._guarded(self._event, msg)

    async def _guarded(self, take, msg) -> None:
        """Whatever a message holds, the subscriber goes on: what was wrong is one line per kind per 10 s."""
        now = time.monotonic()
        try:
            why = take(msg)
        except Exception as exc:  # noqa: BLE001 - nothing from NATS may end the subscriber
            why = f"a message that broke the reader ({exc.__class__.__name__})"
        if why:
            self.complain(why, now)

    def _trusted(self, msg) -> bool:
        return self.signer is None or self.signer.verify(msg.subject, msg.data, msg.headers)

    def _frame(self, msg) -> str:
        if not self._trusted(msg):
            return "frames not signed with the origin's key refused"
        f = self.receiver.feed(msg.data)
        if f is None:
            return ""  # counted by the receiver (bad, old)
        if f.performer != self._pid:
            return "frames naming another performer refused"
        self._last_seq = f.seq
        if self._queue.full():
            self._queue.get_nowait()
        self._queue.put_nowait(f)
        return ""

    def _event(self, msg) -> str:
        if not self._trusted(msg):
            return "events not signed with the origin's key refused"
        ev = parse_event(msg.data)
        if ev is None:
            return "malformed events refused"
        if ev["type"] == "reset":
            notice = E.ResetNotice.from_json(ev)
            if notice is None:
                return "malformed reset events refused"
            self._resets.append(notice)
            del self._resets[:-16]
        elif ev["type"] == "reset_pending":
            pending = E.ResetPending.from_json(ev)
            if pending is None:
                return "malformed countdown events refused"
            self._pending.append(pending)
            del self._pending[:-16]
        elif ev["type"] == "layout":
            try:
                layout = E.Layout.from_json(ev)
            except RemoteProtocolError:
                return "malformed layout events refused"
            now = self.layout
            if now is not None and (layout.names != now.names or layout.parents != now.parents
                                    or layout.sensors != now.sensors):
                return "layout events of another skeleton than the one streaming ignored"
            self.layout = layout
        return ""

    async def frames(self):
        if self.nc is None:
            await self.start()
        while True:
            f = await self._queue.get()
            if f.performer == self._pid:
                yield f

    def take_resets(self) -> list[E.ResetNotice]:
        out, self._resets = self._resets, []
        return out

    def take_pending(self) -> list[E.ResetPending]:
        out, self._pending = self._pending, []
        return out

    async def request_reset(self, kind: str = "full", performer: str = "") -> None:
        await _ask_reset(self.nc, self.subjects["control"], kind, self.opts.name, self.signer, "NATS: reset")

    async def request_assign(self, tracker: str, joint: str) -> None:
        log.warning("NATS: trackers are assigned at the origin's hanim-serve")

    async def close(self) -> None:
        if self.nc is not None:
            try:
                await self.nc.close()
            except Exception:  # noqa: BLE001
                pass
