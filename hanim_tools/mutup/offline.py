"""The server's core run without sockets over a stream of sensor datagrams: the frames every client of
a live ``hanim-serve`` would have received, bit for bit (the same decoders, estimators, hub and body).

Used to export a raw sensor recording through the live pipeline, and by the benchmarks and tests that
measure the body against the simulator's truth.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable

import numpy as np

from hanim_tools.mutup import datagrams as D
from hanim_tools.mutup.actions import SendFrames
from hanim_tools.mutup.config import ServerConfig
from hanim_tools.mutup.core import ServerCore

__all__ = ["run_core", "simulated_frames", "pose_arrays"]

_SOURCE = ("127.0.0.1", 0)


def run_core(cfg: ServerConfig, datagrams: Iterable[tuple[float, int, bytes]], *, resets=(),
             performer: int = 0, quiet: bool = True) -> list[D.Frame]:
    """Feed ``datagrams`` ((seconds, sensor port offset, bytes), in time order) to a core configured by
    ``cfg`` as performer ``performer``'s suit, take each of ``resets`` ((seconds, kind), in order) when its
    time comes, and return the performer's frames, decoded, in order (``raw`` keeps the bytes)."""
    core = ServerCore(cfg)
    n = cfg.n_sensors
    pending = sorted(resets)
    frames: list[D.Frame] = []

    def keep(actions) -> None:
        for a in actions:
            if isinstance(a, SendFrames) and a.performer == performer:
                frames.extend(D.decode_frame(f, n) for f in a.frames)

    server_log = logging.getLogger("hanim_tools.mutup.server")
    level = server_log.level
    if quiet:
        server_log.setLevel(logging.WARNING)
    try:
        now = 0.0
        for now, port, data in datagrams:
            while pending and pending[0][0] <= now:
                _, kind = pending.pop(0)
                keep(core.take_reset(performer, kind, "offline", now))
            keep(core.tick(now, int(now * 1e6)))
            keep(core.sensor_datagram(performer, port, data, _SOURCE, now, int(now * 1e6)))
        keep(core.tick(now + 0.01, int((now + 0.01) * 1e6)))  # the last instant's frame
    finally:
        server_log.setLevel(level)
    return frames


def simulated_frames(rec, cfg: ServerConfig | None = None, *, sensors=None, reset_at: float | None = None,
                     layout: str = "sensor") -> list[D.Frame]:
    """The frames a live server would send for a simulated recording (:func:`hanim_tools.marg.sim.simulate`)
    whose sensors ``sensors`` (default all) send at the recording's times: a full reset at ``reset_at``
    seconds (None: none). The server runs on the recording's true calibration unless ``cfg`` says."""
    from hanim_tools.marg import sim

    cfg = cfg or ServerConfig(calibration=rec.calibration, status_interval=1e9, layout=layout)
    datagrams = ((float(rec.t[i]), k, d) for i, items in sim.udp_datagrams(rec, layout, sensors=sensors)
                 for k, d in items)
    return run_core(cfg, datagrams, resets=() if reset_at is None else [(reset_at, "full")])


def pose_arrays(frames: list[D.Frame], *, calibrated_only: bool = True) -> dict:
    """Frames carrying the body's pose as arrays: ``index`` (N,) each frame's sample number (its
    16-bit counter unwrapped from the first frame's), ``local`` (N, J, 4), ``root`` (N, 3), ``status``
    (N, J); only the calibrated frames unless ``calibrated_only`` is False. One frame per sample
    instant: a heartbeat repeating an instant is left out."""
    keep, last = [], None
    for f in frames:
        if f.local is None or (calibrated_only and not f.calibrated) or f.counter == last:
            continue
        keep.append(f)
        last = f.counter
    if not keep:
        raise ValueError("no frames with a calibrated pose")
    counters = np.array([f.counter for f in keep], dtype=np.int64)
    index = np.concatenate([[0], np.cumsum(np.diff(counters) % 65536)]) + counters[0]
    return {"index": index, "local": np.array([f.local for f in keep]), "root": np.array([f.root for f in keep]),
            "status": np.array([f.status for f in keep])}
