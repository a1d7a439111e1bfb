"""USD out with the motion: the UsdSkel character with a SkelAnimation of time samples.

``timeCodesPerSecond`` is the clip's rate, so time code ``t * rate`` is the sample at ``t``
seconds; with a ``tolerance`` (radians) only the samples some joint needs are written (usd-core
interpolates rotations between them, as slerp does). The root's translation walks with the clip's
(time-sampled ``translations``, in the humanoid's units: its own transform sits on the SkelRoot).
A crate file's samples are streamed into it (:mod:`hanim_tools.exchange.usd_crate`)."""

from __future__ import annotations

import io

import numpy as np

from hanim_tools.exchange.usd_writer import write_usd
from hanim_tools.humanoid.model import Humanoid
from hanim_tools.motion.clip import Clip, keyframes
from hanim_tools.export.skeleton import root_translation

__all__ = ["to_usd_motion", "usd_motion", "write_usd_motion"]


def to_usd_motion(clip: Clip, h: Humanoid, fmt: str = "usda", *, tolerance: float = 0.0) -> bytes:
    buf = io.BytesIO()
    write_usd_motion(clip, h, buf, fmt, tolerance=tolerance)
    return buf.getvalue()


def usd_motion(clip: Clip, h: Humanoid, tolerance: float = 0.0) -> tuple:
    """The ``motion`` the USD writer takes: (times, rotations, the root's translation or None), every
    frame or, with a ``tolerance``, the frames some joint needs."""
    place = root_translation(clip, h)
    if tolerance > 0:
        keep = np.unique(np.concatenate([keyframes(clip.rotations[:, k], clip.times, tolerance)
                                         for k in range(len(clip.names))]))
        return clip.times[keep], clip.rotations[keep], None if place is None else place[keep]
    return clip.times, clip.rotations, place  # the clip's own arrays, not a copy (an hour's are 170 MB)


def write_usd_motion(clip: Clip, h: Humanoid, out, fmt: str = "usda", *, tolerance: float = 0.0) -> None:
    """The motion on the humanoid into the binary stream ``out`` (seekable for a crate file, whose
    samples are streamed into it: an hour's never sit in usd-core)."""
    write_usd(h, out, "usda" if fmt == "usda" else "usdc", motion=usd_motion(clip, h, tolerance), fps=clip.rate)
