"""The streaming driver: sensor orientations -> joint rotations -> outputs.

The thesis's client kept three layers of data, and so does :class:`PoseSolver`:

1. the sensors' own orientations (sensor-to-earth, ENU, as the server sends them);
2. the joint-local rotations of the nested skeleton: for each joint,
   ``c = inverse(t) ⊗ h`` with ``t`` the world orientation of its parent's
   segment and ``h`` its own (thesis chapter III); a joint without a sensor
   takes its parent's orientation;
3. the X3D SFRotation values (unit axis, angle in [0, pi], identity ``0 0 1 0``)
   sent as ``set_rotation`` to each ``hanim_<joint>`` (the ROUTE updates).

Pose calibration (:meth:`PoseSolver.reset`): with the wearer standing in the
H-Anim default pose, the current sensor orientations become the reference.
A segment's world orientation in the X3D frame is then
``W = C^-1 ⊗ S ⊗ S0^-1 ⊗ C``, with ``S0`` the reference and ``C`` the
rotation from the avatar's frame into ENU (:data:`~hanim_tools.quat.Q_ENU_FROM_X3D`
turned about the vertical by the wearer's heading, taken from the root
sensor, which is worn facing forward). Each sensor's mounting on its segment
and the wearer's heading drop out. Until then each sensor is assumed aligned
with its segment and the wearer to face north: ``W = Q_ENU_FROM_X3D^-1 ⊗ S``.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from typing import AsyncIterator, TextIO

import numpy as np

from hanim_tools import quat
from hanim_tools.mutup.client import MutupClient
from hanim_tools.mutup.datagrams import STATUS_NOT_SEEN, STATUS_STALE, Frame
from hanim_tools.motion.body import PoseSolver
from hanim_tools.skeleton import ANDY15_NAMES, ANDY15_PARENTS

__all__ = ["StreamFrame", "EventWriter", "stream", "solve"]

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
    performer: int = 0  # whose frame (the server's performer id; 0 for a server of one)


def solve(solver: PoseSolver, frame: Frame) -> StreamFrame:
    """One frame through the three layers."""
    present = frame.present & ((frame.status & STATUS_NOT_SEEN) == 0)
    w, loc = solver.pose(frame.quats, present)
    stale = [int(k) for k in np.flatnonzero(frame.status & (STATUS_STALE | STATUS_NOT_SEEN))]
    return StreamFrame(frame.seq, frame.timestamp_us, frame.counter, frame.quats, w, loc,
                       quat.to_axis_angle(loc), stale, solver.calibrated)


def _fmt(v: float) -> str:
    text = f"{v:.6f}".rstrip("0").rstrip(".")
    return "0" if text in ("-0", "") else text


class EventWriter:
    """ROUTE updates as text: per frame, one line per changed joint.

    ``text``: ``hanim_l_elbow set_rotation 1 0 0 1.570796`` (DEF name,
    field, x y z angle, six decimals); ``jsonl``: one JSON object per frame
    with the changed joints, the sequence number, the timestamp and the
    stale sensors. A value is "changed" when its six-decimal text differs.
    """

    def __init__(self, out: TextIO, fmt: str = "text", names: list[str] | None = None, performer: str = "") -> None:
        if fmt not in ("text", "jsonl"):
            raise ValueError(f"format must be text or jsonl, got {fmt!r}")
        self.out = out
        self.fmt = fmt
        self.performer = performer  # with several performers: text lines start "NAME: ", JSON has "performer"
        self.defs = ["hanim_" + n for n in (names or ANDY15_NAMES)]
        self._last: list[str | None] = [None] * len(self.defs)

    def write(self, f: StreamFrame) -> int:
        changed = {}
        for j, r in enumerate(f.rotations):
            text = " ".join(_fmt(v) for v in r)
            if text != self._last[j]:
                self._last[j] = text
                changed[self.defs[j]] = text
        if self.fmt == "text":
            lead = f"{self.performer}: " if self.performer else ""
            for name, text in changed.items():
                self.out.write(f"{lead}{name} set_rotation {text}\n")
        else:
            extra = {"performer": self.performer} if self.performer else {}
            self.out.write(json.dumps({**extra, "seq": f.seq, "counter": f.counter, "time_us": f.timestamp_us,
                                       "calibrated": f.calibrated, "stale": f.stale,
                                       "set_rotation": {k: [float(x) for x in v.split()] for k, v in changed.items()}},
                                      separators=(",", ":")) + "\n")
        self.out.flush()
        return len(changed)


def _client(source, name: str, secret: bytes | None) -> MutupClient:
    if isinstance(source, MutupClient) or hasattr(source, "frames"):  # or a NATS subscriber, alike
        return source
    if isinstance(source, tuple):
        host, port = source
        return MutupClient(host, int(port), name=name, secret=secret)
    host, sep, port = str(source).rpartition(":")
    if sep and port.isdigit() and "]" not in port:
        return MutupClient(host.strip("[]"), int(port), name=name, secret=secret)
    return MutupClient(str(source), name=name, secret=secret)


async def stream(source: MutupClient | str | tuple[str, int], *, name: str = "hanim-stream",
                 secret: bytes | None = None, reset: bool = False) -> AsyncIterator[StreamFrame]:
    """Joint rotations from a hanim-serve, frame by frame: ``async for f in stream("host"): ...``.

    ``source`` is a :class:`MutupClient` (connected or not), ``"host"``,
    ``"host:port"`` or ``(host, port)``. The pose solver is built for the
    skeleton the server's welcome names. ``reset``: ask for a full reset as
    soon as frames carry every sensor (none stale or unseen); the server takes
    it after its countdown (``reset_delay``). Resets from the
    server (any client may ask) are applied to the next frame.
    """
    client = _client(source, name, secret)
    solvers: dict[int, PoseSolver] = {}  # one per performer
    parents: tuple | None = None
    asked = not reset
    frames = client.frames()
    try:
        async for frame in frames:
            layout = client.layout
            if layout is not None and layout.parents != parents:
                parents = layout.parents
                solvers.clear()
            pid = frame.flags
            solver = solvers.get(pid)
            if solver is None:
                solver = solvers[pid] = PoseSolver(parents or ANDY15_PARENTS)
            if not asked and not np.any(frame.status & (STATUS_STALE | STATUS_NOT_SEEN)):
                asked = True
                await client.request_reset()
            for notice in client.take_resets():
                target = layout.performer_id(notice.performer) if (layout and notice.performer) else None
                for s in (solvers.values() if target is None else [solvers.get(target)]):
                    if s is not None:
                        s.pending_reset = notice
            out = None
            if solver.pending_reset is not None:
                notice, solver.pending_reset = solver.pending_reset, None
                live = frame.present & ((frame.status & STATUS_NOT_SEEN) == 0)
                changed = solver.reset(frame.quats, live, notice.kind)
                log.info("%s reset by %s at frame %d (%d sensors)", notice.kind, notice.by or "?", frame.seq,
                         len(changed))
                out = solve(solver, frame)
                out.resets = [notice]
            if out is None:
                out = solve(solver, frame)
            out.performer = pid
            yield out
    finally:
        await client.close()
        await frames.aclose()
