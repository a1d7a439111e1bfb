"""A recording (or ground truth) played in the page: the server holds the motion and sends its frames
over the WebSocket, as a live stream's, while the page's timeline says play, pause, where and how fast.

The page shows at once: the recording is read in a thread while the humanoid loads, the page says
"loading", and the timeline comes when the motion is there (an hour at 100 Hz is read in about half a
minute, in a few hundred megabytes, where an X3D of it took two minutes and 2.4 GB before anything
showed).
"""

from __future__ import annotations

import asyncio
import logging
import time

import numpy as np

from hanim_tools import quat
from hanim_tools.aio import cancel_and_wait
from hanim_tools.errors import HanimError
from hanim_tools.motion.clip import Clip

__all__ = ["Playback"]

log = logging.getLogger(__name__)

MAX_SPEED = 16.0
SEND_RATE = 60.0  # frames a second to the page at most (it draws at 30 to 60)


class Playback:
    """The page's side of a recording: ``load`` it (a function returning a Clip, run in a thread), then
    the page's ``play``/``pause``/``seek``/``speed`` messages drive a task that sends its frames."""

    def __init__(self, viewer) -> None:
        self.viewer = viewer
        self.clip: Clip | None = None
        self.t = 0.0
        self.speed = 1.0
        self.playing = False
        self.error: str | None = None
        self._task: asyncio.Task | None = None
        self._wake = asyncio.Event()
        self._joints: np.ndarray | None = None
        viewer.on_message = self.page_message
        viewer.config["playback"] = {"state": "loading"}

    async def load(self, read) -> None:
        """Read the motion (``read()`` returns a Clip) without blocking the page, then tell the pages."""
        try:
            clip = await asyncio.to_thread(read)
        except HanimError as exc:
            self.error = str(exc)
            self._state({"state": "error", "reason": self.error})
            return
        names = self.viewer.config["frame_joints"]
        index = {n: k for k, n in enumerate(clip.names)}
        self._joints = np.array([index.get(n, -1) for n in names])
        self.clip = clip
        rest = clip.rest_root if clip.rest_root is not None else np.zeros(3)
        self.viewer.config["rest_roots"] = {"0": [float(v) for v in rest]}
        self._state({"state": "ready", "duration": clip.duration, "frames": clip.frames, "rate": clip.rate})
        self.send(0.0)
        self._task = asyncio.ensure_future(self._run())

    def _state(self, state: dict) -> None:
        self.viewer.config["playback"] = state
        self.viewer.broadcast({"type": "hello", **self.viewer.config})

    def frame(self, t: float) -> dict:
        """The page's frame message of the sample at ``t`` seconds (the one at or before it)."""
        c = self.clip
        i = int(np.clip(np.searchsorted(c.times, t + 1e-9, side="right") - 1, 0, c.frames - 1))
        q = np.where((self._joints >= 0)[:, None], c.rotations[i, np.maximum(self._joints, 0)], quat.identity())
        rest = c.rest_root if c.rest_root is not None else np.zeros(3)
        root = rest + (c.translation[i] if c.translation is not None else 0.0)
        return {"type": "frame", "seq": i, "counter": i, "t_us": int(time.time() * 1e6),
                "rot": np.round(quat.to_axis_angle(q), 6).tolist(), "stale": [], "calibrated": True,
                "performer": 0, "root": np.round(root, 4).tolist(), "inferred": [], "contact": [],
                "time": round(float(c.times[i]), 4), "playing": self.playing, "speed": self.speed}

    def send(self, t: float) -> None:
        self.t = float(np.clip(t, 0.0, self.clip.duration))
        self.viewer.broadcast(self.frame(self.t))

    async def page_message(self, msg: dict) -> None:
        """``{"type": "play" | "pause" | "seek", "t": seconds}``, ``{"type": "speed", "speed": x}`` (checked)."""
        if self.clip is None:
            return
        kind = msg.get("type")
        t = msg.get("t", self.t)
        if type(t) not in (int, float) or not np.isfinite(t):
            return
        if kind == "speed":
            s = msg.get("speed")
            if type(s) in (int, float) and 0 < s <= MAX_SPEED:
                self.speed = float(s)
        elif kind in ("play", "pause", "seek"):
            self.playing = kind == "play" or (kind == "seek" and self.playing)
            self.send(float(t))
        self._wake.set()

    async def _run(self) -> None:
        period = max(1.0 / SEND_RATE, 1.0 / self.clip.rate)
        last = time.monotonic()
        while True:
            if not self.playing:
                self._wake.clear()
                await self._wake.wait()
                last = time.monotonic()
                continue
            await asyncio.sleep(period)
            now = time.monotonic()
            t = self.t + (now - last) * self.speed
            last = now
            self.send(0.0 if t > self.clip.duration else t)  # it loops, as the X3D clocks did

    async def close(self) -> None:
        await cancel_and_wait(self._task)
