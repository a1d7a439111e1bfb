"""Motion files by their content: a frame recording or a raw sensor recording (MCAP), a raw MARG byte stream or
hanim-sim ground truth (.npz) as a clip."""

from __future__ import annotations

import io
from dataclasses import dataclass

import numpy as np

from hanim_tools import files
from hanim_tools.errors import HanimError
from hanim_tools.marg.calibration import Calibration
from hanim_tools.motion.clip import Clip
from hanim_tools.motion.proportions import BodyDescription
from hanim_tools.recording.mcap_io import clip_of, kind_of, read

__all__ = ["load_clip", "MCAP_MAGIC", "RawOptions"]

MCAP_MAGIC = b"\x89MCAP0\r\n"


@dataclass
class RawOptions:
    """How a raw sensor recording becomes motion (:func:`hanim_tools.recording.raw.raw_clip`)."""

    calibration: Calibration | None = None
    estimator: str = "vqf-offline"
    reset_at: float | None = None
    body: BodyDescription | None = None
    rate: float | None = None


def load_clip(path: str, performer: str | None = None, *, uncalibrated: bool = False,
              raw: RawOptions | None = None) -> Clip:
    """A recording (of one performer: ``performer``, default the first), a raw sensor recording or a
    ground truth file as a clip, told apart by their first bytes (never by the extension); a frame
    recording's frames before its first full reset are left out unless ``uncalibrated``; a raw one is
    fused and solved as ``raw`` says."""
    with files.open_binary(path, "recording") as f:
        head = f.read(8)
    raw = raw or RawOptions()
    if head == MCAP_MAGIC:
        if kind_of(path) == "sensors":
            return _raw(path, raw)
        return clip_of(read(path, sensors=False), performer, uncalibrated=uncalibrated)
    if head[:2] == b"PK":
        data = files.read_bytes(path, "ground truth")
        try:
            with np.load(io.BytesIO(data), allow_pickle=False) as npz:
                return Clip.from_truth({k: npz[k] for k in npz.files})
        except ValueError as exc:
            raise HanimError(f"{path}: not readable ground truth: {exc}") from None
    from hanim_tools.recording.raw import NoSamples

    try:
        return _raw(path, raw)
    except NoSamples:
        raise HanimError(f"{path}: neither an MCAP recording, hanim-sim ground truth (.npz) nor a raw MARG "
                         "byte stream") from None


def _raw(path: str, o: RawOptions) -> Clip:
    from hanim_tools.recording.raw import raw_clip

    return raw_clip(path, o.calibration, estimator=o.estimator, reset_at=o.reset_at, body=o.body, rate=o.rate)
