"""Motion files by their content: a frame recording (MCAP) or hanim-sim ground truth (.npz) as a clip."""

from __future__ import annotations

import io

import numpy as np

from hanim_tools import files
from hanim_tools.errors import HanimError
from hanim_tools.motion.clip import Clip
from hanim_tools.recording.mcap_io import clip_of, read

__all__ = ["load_clip", "MCAP_MAGIC"]

MCAP_MAGIC = b"\x89MCAP0\r\n"


def load_clip(path: str, performer: str | None = None, *, uncalibrated: bool = False) -> Clip:
    """A recording (of one performer: ``performer``, default the first) or ground truth file as a clip,
    told apart by their first bytes (never by the extension); a recording's frames before its first full
    reset are left out unless ``uncalibrated``."""
    with files.open_binary(path, "recording") as f:
        head = f.read(8)
    if head == MCAP_MAGIC:
        return clip_of(read(path), performer, uncalibrated=uncalibrated)
    if head[:2] == b"PK":
        data = files.read_bytes(path, "ground truth")
        try:
            with np.load(io.BytesIO(data), allow_pickle=False) as npz:
                return Clip.from_truth({k: npz[k] for k in npz.files})
        except ValueError as exc:
            raise HanimError(f"{path}: not readable ground truth: {exc}") from None
    raise HanimError(f"{path}: neither an MCAP recording nor hanim-sim ground truth (.npz)")
