"""Motion files by their content: a frame recording or a raw sensor recording (MCAP), captured motion (BVH,
retargeted onto the humanoid it will move), a raw MARG byte stream or hanim-sim ground truth (.npz) as a clip."""

from __future__ import annotations

import io
import logging
from dataclasses import dataclass, field

import numpy as np

from hanim_tools import files
from hanim_tools.errors import HanimError
from hanim_tools.marg.calibration import Calibration
from hanim_tools.motion.bvh_reader import looks_like_bvh, parse_bvh
from hanim_tools.motion.clip import Clip
from hanim_tools.motion.proportions import BodyDescription
from hanim_tools.recording.mcap_io import clip_of, kind_of, read

__all__ = ["load_clip", "MCAP_MAGIC", "RawOptions", "BvhOptions", "read_bvh"]

log = logging.getLogger(__name__)

MCAP_MAGIC = b"\x89MCAP0\r\n"


@dataclass
class RawOptions:
    """How a raw sensor recording becomes motion (:func:`hanim_tools.recording.raw.raw_clip`)."""

    calibration: Calibration | None = None
    estimator: str = "vqf-offline"
    reset_at: float | None = None
    body: BodyDescription | None = None
    rate: float | None = None


@dataclass
class BvhOptions:
    """How captured motion (BVH) goes onto a humanoid (:func:`hanim_tools.motion.retarget.retarget`): the
    file's ``unit`` (None: by the stated rule), a ``mapping`` of humanoid joints to the file's, the rest
    ``reference``; ``report`` is filled in with what was matched, dropped and inferred."""

    unit: str | None = None
    mapping: dict[str, str] = field(default_factory=dict)
    reference: str | int = "auto"
    report: object | None = None


def read_mapping(items: list[str]) -> dict[str, str]:
    """``--map`` values as one mapping of humanoid joints to a clip's: ``JOINT=CLIP_JOINT`` pairs, or JSON
    files of an object of them."""
    import json

    out: dict[str, str] = {}
    for item in items:
        a, sep, b = item.partition("=")
        if sep:
            if not a or not b:
                raise HanimError(f"--map expects JOINT=CLIP_JOINT or a file, got {item!r}")
            out[a] = b
            continue
        text = files.read_text(item, "joint map", limit=1 << 20)
        try:
            data = json.loads(text)
        except (ValueError, RecursionError) as exc:
            raise HanimError(f"{item}: not a JSON joint map: {exc}") from None
        if not isinstance(data, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in data.items()):
            raise HanimError(f"{item}: a joint map is a JSON object of humanoid joint names to the clip's")
        out.update(data)
    return out


def read_bvh(path: str):
    """A BVH file as a :class:`~hanim_tools.motion.bvh_reader.Bvh` (one line naming the file and line when
    it is not one)."""
    return parse_bvh(files.read_text(path, "motion"), files.display_name(path))


def load_clip(path: str, performer: str | None = None, *, uncalibrated: bool = False,
              raw: RawOptions | None = None, onto=None, bvh: BvhOptions | None = None) -> Clip:
    """A recording (of one performer: ``performer``, default the first), a raw sensor recording, captured
    motion (BVH) or a ground truth file as a clip, told apart by their first bytes (never by the
    extension); a frame recording's frames before its first full reset are left out unless
    ``uncalibrated``; a raw one is fused and solved as ``raw`` says; a BVH file is retargeted onto the
    humanoid ``onto`` (a rebased humanoid in the local layout; default the bundled Andy) as ``bvh`` says."""
    with files.open_binary(path, "recording") as f:
        head = f.read(64)
    raw = raw or RawOptions()
    if looks_like_bvh(head):
        return _bvh(path, onto, bvh or BvhOptions())
    head = head[:8]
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


def _bvh(path: str, onto, o: BvhOptions) -> Clip:
    from hanim_tools.motion.retarget import retarget, target_of

    if onto is None:
        from hanim_tools.humanoid.rebase import RebaseOptions, rebase

        onto = rebase(files.read_humanoid(files.bundled_model()), RebaseOptions(layout="local"))
    clip, report = retarget(read_bvh(path), target_of(onto), mapping=o.mapping, unit=o.unit, reference=o.reference)
    o.report = report
    for line in report.lines():
        log.info("%s: %s", files.display_name(path), line)
    return clip


def _raw(path: str, o: RawOptions) -> Clip:
    from hanim_tools.recording.raw import raw_clip

    return raw_clip(path, o.calibration, estimator=o.estimator, reset_at=o.reset_at, body=o.body, rate=o.rate)
