"""Recordings played back: a frame recording as the source of a MUTUP server, a raw one into a server's
sensor ports, each at the pace it was recorded.

:class:`ReplaySource` hands the server every frame of a recording with fresh sequence numbers and
timestamps (every other byte as recorded), and each recorded reset at the frame it was taken at, so
clients see what the live server's clients saw. :func:`send_sensor_datagrams` sends a raw
recording's datagrams to a hanim-serve's sensor ports, where they become the same frames again.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import socket
import time
from pathlib import Path

import numpy as np

from hanim_tools.aio import cancel_and_wait
from hanim_tools.errors import HanimError
from hanim_tools.mutup import datagrams as D
from hanim_tools.mutup import events as E
from hanim_tools.mutup.config import PerformerSpec, ServerConfig
from hanim_tools.recording.mcap_io import Recording, SensorRecording, sample_times

__all__ = ["recording_of_clip", "ReplaySource", "replay_server", "send_sensor_datagrams", "window", "shown_name"]

log = logging.getLogger(__name__)


def window(t: np.ndarray, start: float | None, end: float | None) -> np.ndarray:
    """Which times (s) lie from ``start`` to ``end`` (either open when None)."""
    return (t >= (start or 0.0) - 1e-9) & (t <= (np.inf if end is None else end) + 1e-9)


def _check_speed(speed: float) -> None:
    if not speed > 0 or speed != speed or speed == float("inf"):
        raise HanimError(f"--speed must be a positive number, got {speed}")


def shown_name(path: str) -> str:
    """A recording's file name as a replay's welcome says it (printable, at most MAX_NAME characters)."""
    return "".join(c for c in Path(path).name if c.isprintable())[:E.MAX_NAME]


def replay_server(rec: Recording, base: ServerConfig, name: str, **play) -> tuple[ServerConfig, ReplaySource]:
    """A server that replays ``rec`` (named ``name`` in its welcome): ``base`` for its addresses and limits,
    the recording's skeleton, rate, estimator and bodies; ``play``: :class:`ReplaySource`'s pace and window."""
    if not rec.frames:
        raise HanimError(f"{name}: the recording holds no frames")
    lay = rec.layout
    cfg = dataclasses.replace(
        base, layout="none", names=lay.names, parents=lay.parents, rate_hz=lay.rate, estimator=lay.estimator,
        calibrated=lay.calibrated, replay=name,
        performers=tuple(PerformerSpec(n, shape=lay.body_of(n)) for n in lay.roster.names))
    return cfg, ReplaySource(rec, **play)


class ReplaySource:
    """The frames of a recording as a server's source, re-sent at their pace; ``done`` is set when a
    replay that does not loop has sent its last frame. A recording's frames carry the body's pose and
    its calibration (or, from an older server, the sensors' orientations, which the replay's server
    solves, with the recorded resets): a client's request for a reset is not the replay's to take."""

    decides_resets = True

    def __init__(self, rec: Recording, *, speed: float = 1.0, start: float | None = None, end: float | None = None,
                 loop: bool = False) -> None:
        _check_speed(speed)
        t = sample_times(rec)  # as the exporter takes them
        keep = window(t, start, end)
        if not keep.any():
            raise HanimError(f"no frames between {start} s and {end} s of the recording")
        self.frames = rec.frames.where(keep)  # a Frame per row, rebuilt as it is sent
        self.times = (t[keep] - t[keep][0]) / speed
        roster = rec.layout.roster
        self.resets = {(roster.id_of(r.performer) or 0, r.seq): r for r in rec.resets}
        self.loop = loop
        self.plays = 0
        self.done = asyncio.Event()
        self._task: asyncio.Task | None = None

    @property
    def duration(self) -> float:
        return float(self.times[-1])

    async def start(self, feed) -> None:
        self._task = asyncio.ensure_future(self._play(feed))
        self._task.add_done_callback(lambda _: self.done.set())

    def reset(self, pid: int, kind: str, by: str) -> None:
        log.info("%s reset by %s not taken: a replay shows the recording's calibration", kind, by)

    async def close(self) -> None:
        await cancel_and_wait(self._task)

    async def _play(self, feed) -> None:
        while True:
            t0 = time.monotonic()
            for f, t in zip(self.frames, self.times):
                delay = t0 + t - time.monotonic()
                if delay > 0:
                    await asyncio.sleep(delay)
                pid = f.performer
                r = self.resets.get((pid, f.seq))
                if f.local is None:
                    # an older recording (sensor orientations only): the server's body solves it, and takes
                    # its resets at the frames they were taken at
                    if r is not None:
                        feed.take_reset(pid, r.kind, r.by or "hanim-replay")
                    feed.orientations(pid, f.quats, f.status, f.counter)
                    continue
                if r is not None:
                    feed.relay_reset(pid, r.kind, r.by or "hanim-replay")  # taken at the frame sent next
                feed.frames(pid, [D.restamp(f.raw, 0, time.time_ns() // 1000)], renumber=True)
            self.plays += 1
            if not self.loop:
                return


async def send_sensor_datagrams(rec: SensorRecording, host: str, base_port: int, *, speed: float = 1.0,
                                start: float | None = None, end: float | None = None, loop: bool = False,
                                stop: asyncio.Event | None = None) -> tuple[int, int]:
    """Send a raw recording's datagrams to ``host``'s sensor ports from ``base_port`` at their recorded
    pace, until done (or ``stop`` is set); (datagrams sent, datagrams that could not be sent)."""
    if not rec.datagrams:
        raise HanimError("the recording holds no sensor datagrams")
    _check_speed(speed)
    t = (np.array([d[1] for d in rec.datagrams], dtype=np.int64) - rec.datagrams[0][1]) * 1e-9
    keep = window(t, start, end)
    items = [d for d, k in zip(rec.datagrams, keep) if k]
    if not items:
        raise HanimError(f"no datagrams between {start} s and {end} s of the recording")
    times = (t[keep] - t[keep][0]) / speed
    stop = stop or asyncio.Event()
    sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_DGRAM)
    sent = errors = 0
    try:
        while not stop.is_set():
            t0 = time.monotonic()
            for (k, _, data), when in zip(items, times):
                delay = t0 + when - time.monotonic()
                if delay > 0:
                    await asyncio.sleep(delay)
                if stop.is_set():
                    break
                try:
                    sock.sendto(data, (host, base_port + k))
                    sent += 1
                except OSError:
                    errors += 1
            if not loop:
                break
    finally:
        sock.close()
    return sent, errors


def recording_of_clip(clip, name: str = "") -> Recording:
    """A clip on the 15 joints (a BVH file retargeted onto Andy, an IMU log, hanim-sim's truth) as a frame
    recording a replay serves: one calibrated frame per sample carrying the pose, its counter the sample's
    number at the clip's rate, the performer's body (its rest root) in the layout."""
    from hanim_tools.mutup.events import BodyShape, Layout
    from hanim_tools.recording.table import FrameTable
    from hanim_tools.skeleton import ANDY15_NAMES, ANDY15_OFFSETS

    if list(clip.names) != list(ANDY15_NAMES):
        raise HanimError(f"{name or 'the clip'}: a replay serves the 15 joints of the thesis's skeleton; this clip "
                         f"has {len(clip.names)} ({', '.join(clip.names[:4])}...)")
    offsets = np.array(ANDY15_OFFSETS, dtype=float)
    rest = np.zeros(3) if clip.rest_root is None else np.asarray(clip.rest_root, dtype=float)
    offsets[0] = rest
    layout = Layout(tuple(clip.names), tuple(clip.parents), rate=float(clip.rate), estimator="",
                    calibrated=True, bodies=(("default", BodyShape(1.75, (), tuple(map(tuple, offsets)))),),
                    replay=name)
    table = FrameTable(len(clip.names), sensors=False)
    status = np.zeros(len(clip.names), dtype=np.uint8)
    t0 = time.time_ns()
    for i in range(clip.frames):
        root = rest + (clip.translation[i] if clip.translation is not None else 0.0)
        data = D.encode_frame(i, i, (t0 // 1000) + int(clip.times[i] * 1e6), None, status,
                              local=clip.rotations[i], root=root, calibrated=True)
        table.append(data, t0 + int(clip.times[i] * 1e9))
    return Recording(layout, table)
