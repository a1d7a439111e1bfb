"""The client's driver: a server's frames as joint rotations per performer, and the sinks they feed.

The server solves each performer's body (docs/architecture.md: resets, joints, the root's place) and
every frame carries it; :func:`stream` turns each frame into a :class:`StreamFrame` (the sensors'
orientations, the segments' world orientations, the joint-local rotations and their X3D SFRotation
values, the root's place, which joints are stale, inferred or standing) with the reset notices taken
at it. :func:`run` feeds them to :class:`Sink` objects: ROUTE events or JSON lines
(:class:`EventSink`), the reset countdown, a status log, and the adapters' and the page's sinks.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
from dataclasses import dataclass, field
from typing import AsyncIterator, TextIO

import numpy as np

from hanim_tools import quat
from hanim_tools.errors import HanimError
from hanim_tools.motion.body import world_of
from hanim_tools.mutup.client import FrameSource, MutupClient
from hanim_tools.mutup.datagrams import STATUS_CONTACT, STATUS_INFERRED, STATUS_NOT_SEEN, STATUS_STALE, Frame
from hanim_tools.mutup.events import Layout, ResetPending, SensorPanel
from hanim_tools.skeleton import ANDY15_NAMES, ANDY15_PARENTS

__all__ = ["StreamFrame", "EventWriter", "stream", "server_address", "Sink", "EventSink", "CountdownSink",
           "StatusLogSink", "LayoutNoticeSink", "run", "POSES"]

log = logging.getLogger(__name__)

@dataclass
class StreamFrame:
    """One frame through the three layers; arrays (n, 4), in the joint order of the server's layout."""

    seq: int
    timestamp_us: int
    counter: int  # the sensors' sample counter of the frame
    sensors: np.ndarray  # sensor-to-earth, ENU
    world: np.ndarray  # segment-to-world, X3D frame
    local: np.ndarray  # joint-local rotations, X3D frame
    rotations: np.ndarray  # SFRotation x, y, z, angle
    stale: list[int]
    calibrated: bool
    resets: list = field(default_factory=list)  # the reset notices (events.ResetNotice) taken at this frame
    performer: int = 0  # whose frame (its id in the layout's roster)
    root: np.ndarray = field(default_factory=lambda: np.zeros(3))  # the root joint's place, metres (floor y = 0)
    inferred: list[int] = field(default_factory=list)  # joints without a sensor, following the body's rules
    contact: list[int] = field(default_factory=list)  # ankle joints whose foot stands on the floor


def posed(frame: Frame, parents) -> StreamFrame:
    """A frame that carries the body's pose (the server solved it) as the stream's frame."""
    status = frame.status
    stale = [int(k) for k in np.flatnonzero((status & (STATUS_STALE | STATUS_NOT_SEEN)) & ~(status & STATUS_INFERRED))]
    return StreamFrame(frame.seq, frame.timestamp_us, frame.counter, frame.quats, world_of(frame.local, parents),
                       frame.local, quat.to_axis_angle(frame.local), stale, frame.calibrated,
                       root=np.asarray(frame.root, dtype=float),
                       inferred=[int(k) for k in np.flatnonzero(status & STATUS_INFERRED)],
                       contact=[int(k) for k in np.flatnonzero(status & STATUS_CONTACT)])


def _fmt(v: float) -> str:
    text = f"{v:.6f}".rstrip("0").rstrip(".")
    return "0" if text in ("-0", "") else text


class EventWriter:
    """ROUTE updates as text: per frame, one line per changed joint.

    ``text``: ``hanim_l_elbow set_rotation 1 0 0 1.570796`` (DEF name,
    field, x y z angle, six decimals), and ``hanim_HumanoidRoot set_translation x y z`` (the root's
    place in metres, to the millimetre) when it moves; ``jsonl``: one JSON object per frame with the changed joints,
    the root's place, the sequence number, the timestamp and the stale sensors. A value is "changed"
    when its text differs.
    """

    def __init__(self, out: TextIO, fmt: str = "text", names: list[str] | None = None, performer: str = "") -> None:
        if fmt not in ("text", "jsonl"):
            raise ValueError(f"format must be text or jsonl, got {fmt!r}")
        self.out = out
        self.fmt = fmt
        self.performer = performer  # with several performers: text lines start "NAME: ", JSON has "performer"
        self.defs = ["hanim_" + n for n in (names or ANDY15_NAMES)]
        self._last: list[str | None] = [None] * len(self.defs)
        self._root: str | None = None

    def write(self, f: StreamFrame) -> int:
        changed = {}
        for j, r in enumerate(f.rotations):
            text = " ".join(_fmt(v) for v in r)
            if text != self._last[j]:
                self._last[j] = text
                changed[self.defs[j]] = text
        root = " ".join(f"{v:.3f}" for v in f.root)
        moved = root != self._root
        self._root = root
        if self.fmt == "text":
            lead = f"{self.performer}: " if self.performer else ""
            for name, text in changed.items():
                self.out.write(f"{lead}{name} set_rotation {text}\n")
            if moved:
                self.out.write(f"{lead}{self.defs[0]} set_translation {root}\n")
        else:
            extra = {"performer": self.performer} if self.performer else {}
            self.out.write(json.dumps({**extra, "seq": f.seq, "counter": f.counter, "time_us": f.timestamp_us,
                                       "calibrated": f.calibrated, "stale": f.stale,
                                       "root": [round(float(v), 4) for v in f.root],
                                       "set_rotation": {k: [float(x) for x in v.split()] for k, v in changed.items()}},
                                      separators=(",", ":")) + "\n")
        self.out.flush()
        return len(changed)


def server_address(text: str, default_port: int = 7000) -> tuple[str, int]:
    """``HOST``, ``HOST:PORT`` or ``[v6]:PORT`` (a bare IPv6 address too) as (host, port)."""
    text = text.strip()
    if text.startswith("["):
        host, sep, rest = text[1:].partition("]")
        if not sep or (rest and not (rest.startswith(":") and rest[1:].isdigit())):
            raise HanimError(f"{text!r} is not HOST, HOST:PORT or [IPv6]:PORT")
        port = int(rest[1:]) if rest else default_port
    elif text.count(":") == 1:
        host, _, port_text = text.partition(":")
        if not port_text.isdigit():
            raise HanimError(f"{text!r} is not HOST, HOST:PORT or [IPv6]:PORT")
        port = int(port_text)
    else:  # a host name, an IPv4 address or a bare IPv6 address
        host, port = text, default_port
    if not host or not 0 < port < 65536:
        raise HanimError(f"{text!r} is not HOST, HOST:PORT or [IPv6]:PORT")
    return host, port


def _client(source, name: str, secret: bytes | None) -> FrameSource:
    if isinstance(source, FrameSource):  # a MUTUP client, or a NATS subscriber
        return source
    if isinstance(source, tuple):
        host, port = source
        return MutupClient(host, int(port), name=name, secret=secret)
    host, port = server_address(str(source))
    return MutupClient(host, port, name=name, secret=secret)


class _Ready:
    """Whether the sensors are all there: none stale, and the ones heard from the same for half a second
    (a suit's sensors start at slightly different times; a tracker set has joints with no tracker)."""

    def __init__(self) -> None:
        self.seen: frozenset = frozenset()
        self.since = 0

    def see(self, frame: Frame) -> bool:
        status = frame.status
        # a sensor never heard from is stale too: it has no tracker; nor has one the server's body infers
        # (stale so long it is taken as gone: one stray datagram to an unworn sensor's port)
        heard = ((status & STATUS_NOT_SEEN) == 0) & ((status & STATUS_INFERRED) == 0)
        if np.any((status & STATUS_STALE).astype(bool) & heard):
            self.seen, self.since = frozenset(), 0
            return False
        live = frozenset(int(k) for k in np.flatnonzero(heard))
        if not live or live != self.seen:
            self.seen, self.since = live, 0
            return False
        self.since += 1
        return self.since >= 50 or len(live) == len(status)


async def stream(source: FrameSource | str | tuple[str, int], *, name: str = "hanim-stream",
                 secret: bytes | None = None, reset: bool = False) -> AsyncIterator[StreamFrame]:
    """Joint rotations from a hanim-serve, frame by frame: ``async for f in stream("host"): ...``.

    ``source`` is a :class:`MutupClient` (connected or not), ``"host"``,
    ``"host:port"``, ``"[v6]:port"`` or ``(host, port)``. The server solves the body (its resets, the
    joints, the root's place) and every frame carries it, on the skeleton its welcome names; each frame
    comes with the reset notices taken at it. ``reset``: ask for a full reset as soon as the sensors are
    all there (none stale); the server takes it after its countdown (``reset_delay``).
    """
    client = _client(source, name, secret)
    pending: dict[int, list] = {}  # per performer: reset notices to tell with its next frame
    asked = not reset
    ready = _Ready()
    frames = client.frames()
    try:
        async for frame in frames:
            if frame.local is None:  # no server of this protocol sends one; a frame without the body is no pose
                continue
            layout = client.layout
            pid = frame.performer
            if not asked and ready.see(frame):
                asked = True
                await client.request_reset()
            for notice in client.take_resets():
                target = layout.roster.id_of(notice.performer) if layout is not None else None
                pending.setdefault(pid if target is None else target, []).append(notice)
            out = posed(frame, layout.parents if layout is not None else ANDY15_PARENTS)
            out.resets = pending.pop(pid, [])
            out.performer = pid
            yield out
    finally:
        await client.close()
        await frames.aclose()


class Sink:
    """One output of the stream (the events on stdout, VMC, the page): a method per event, each a
    no-op here. :func:`run` calls them in order, every frame after the layout it belongs to."""

    def on_layout(self, layout: Layout) -> None:
        """The server's layout: at the first frame, and again whenever it changes."""

    def on_frame(self, f: StreamFrame) -> None:
        """A frame, with the resets taken at it (``f.resets``)."""

    def on_pending(self, pending: ResetPending) -> None:
        """A reset asked for, waiting for the body to keep still, or cancelled."""

    def on_panel(self, panel: SensorPanel | None) -> None:
        """The server's sensor (tracker) panel changed."""

    def on_upstream(self, state: str, reason: str) -> None:
        """Whether the server, and where its frames come from, are there ('connected', 'down')."""

    async def close(self) -> None:
        """The stream ended."""


class EventSink(Sink):
    """The joint updates as ROUTE events, one :class:`EventWriter` per performer (lines of several
    performers are named)."""

    def __init__(self, out: TextIO, fmt: str = "text") -> None:
        self.out = out
        self.fmt = fmt
        self.writers: dict[int, EventWriter] = {}

    def on_layout(self, layout: Layout) -> None:
        roster = layout.roster
        self.writers = {pid: EventWriter(self.out, self.fmt, list(layout.names), "" if roster.single else name)
                        for pid, name in roster.members}

    def on_frame(self, f: StreamFrame) -> None:
        w = self.writers.get(f.performer)
        if w is not None:
            w.write(f)


POSES = {"full": "stand in the default pose (arms at the sides, facing forward)",
         "yaw": "face forward", "mounting": "bend forward at hips and knees, arms hanging (the skiing pose)"}


class CountdownSink(Sink):
    """What the wearer must do and when, on a terminal (stderr), whatever else the stream writes: the
    countdown of each reset and its result."""

    def __init__(self, out: TextIO) -> None:
        self.out = out

    def on_pending(self, p: ResetPending) -> None:
        if p.state == "counting":
            text = f"{p.kind} reset by {p.by or '?'} in {p.delay:g} s: {POSES[p.kind]}"
        elif p.state == "waiting":
            text = f"{p.kind} reset by {p.by or '?'}: waiting for the body to keep still"
        else:
            text = f"{p.kind} reset by {p.by or '?'} cancelled: {p.reason}"
        self.out.write(text + "\n")
        self.out.flush()

    def on_frame(self, f: StreamFrame) -> None:
        for r in f.resets:
            self.out.write(f"{r.kind} reset by {r.by or '?'} taken at frame {f.seq}\n")
            self.out.flush()


class StatusLogSink(Sink):
    """A line every ``every`` seconds in the log: frames, gaps, stale sensors, calibration."""

    def __init__(self, receiver, every: float = 5.0) -> None:
        self.receiver = receiver
        self.every = every
        self.names: tuple[str, ...] = ()
        self._last = time.monotonic()

    def on_layout(self, layout: Layout) -> None:
        self.names = layout.names

    def on_frame(self, f: StreamFrame) -> None:
        now = time.monotonic()
        if now - self._last < self.every:
            return
        self._last = now
        r = self.receiver()
        log.info("frames %d | gaps %d | old %d | bad %d | stale %s | %s", r.received, r.gaps, r.old, r.bad,
                 ",".join(self.names[k] for k in f.stale if k < len(self.names)) or "none",
                 "calibrated" if f.calibrated else "uncalibrated")


class LayoutNoticeSink(Sink):
    """What the welcome says that a user must hear whatever the output: a replay, a server on nominal
    calibration (said with --events too, where the status lines are not: it was lost there)."""

    def on_layout(self, layout: Layout) -> None:
        if layout.replay:
            log.info("the server replays the recording %s%s", layout.replay,
                     " (made on nominal sensor calibration)" if layout.calibrated is False else "")
        elif layout.calibrated is False:
            log.warning("the hanim-serve runs on nominal sensor calibration: orientations may drift "
                        "or be off (start it with --calibration FILE)")


def _upstream_of(client, where: str) -> tuple[str, str]:
    up = client.upstream
    if not client.connected.is_set():
        why = client.last_refusal  # "the server is behind" reaches the page, not only the log
        return "down", f"no connection to the hanim-serve at {where}" + (f": {why}" if why else "")
    if up.state != "connected":
        return "down", f"the hanim-serve at {where} has lost its source: {up.reason}"
    return "connected", ""


async def run(client, sinks: list[Sink], *, reset: bool = False, count: int | None = None,
              duration: float | None = None, where: str = "") -> int:
    """Stream from ``client`` into every sink until it ends, ``count`` frames or ``duration`` seconds;
    returns the frames streamed. The server's presence (and its source's) is watched and told to the
    sinks as it changes; a lost source is logged."""
    where = where or client.where
    state: tuple | None = None

    def watch() -> None:
        nonlocal state
        now = _upstream_of(client, where)
        if now != state:
            up = client.upstream
            if state is not None and (up.state != "connected"
                                      or state[1].startswith("the hanim-serve")):
                (log.warning if now[0] != "connected" else log.info)("%s", now[1] or f"streaming from {where} again")
            state = now
            for s in sinks:
                s.on_upstream(*now)

    async def watcher() -> None:
        while True:
            watch()
            await asyncio.sleep(0.2)

    task = asyncio.ensure_future(watcher())
    layout = panel = None
    n = 0
    start = time.monotonic()
    try:
        async for f in stream(client, reset=reset):
            n += 1
            if client.layout is not None and client.layout != layout:
                layout = client.layout
                for s in sinks:
                    s.on_layout(layout)
            for p in client.take_pending():
                for s in sinks:
                    s.on_pending(p)
            if client.panel is not panel:
                panel = client.panel
                for s in sinks:
                    s.on_panel(panel)
            for s in sinks:
                s.on_frame(f)
            if (count and n >= count) or (duration and time.monotonic() - start >= duration):
                break
    finally:
        task.cancel()
        for s in sinks:
            await s.close()
    return n
