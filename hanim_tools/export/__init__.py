"""Motion out: a clip (:class:`~hanim_tools.motion.clip.Clip`) on a humanoid, to the tools people animate with.

One writer module per format, chosen by the output's extension (:data:`WRITERS`):
``.bvh`` (:mod:`.bvh`), ``.x3d`` (:mod:`.x3d_anim`: X3D 4.0 HAnimMotion, or for 3.3 a TimeSensor
with an OrientationInterpolator per joint), ``.usda``/``.usdc``/``.usd`` (:mod:`.usd`: a
UsdSkel SkelAnimation of time samples) and ``.glb``/``.gltf`` (:mod:`.gltf`: a skinned mesh, its
skeleton and one animation). Each takes the rebased humanoid (``local`` layout: every joint's place
is its translation, no rest rotations, so a joint-local rotation means the same in every format)
and the clip already on its joints (:func:`prepare`). The root walks with the clip's translation,
scaled to the humanoid's proportions (:func:`~.skeleton.root_track`); BVH and glTF are written in
metres (the humanoid's own scale applied), X3D and USD in the humanoid's own frame.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hanim_tools.errors import HanimError
from hanim_tools.formats import Registry, Writer
from hanim_tools.humanoid.model import Humanoid
from hanim_tools.motion.clip import Clip
from hanim_tools.export.bvh import write_bvh
from hanim_tools.export.gltf import write_gltf
from hanim_tools.export.skeleton import skeleton_of
from hanim_tools.export.usd import write_usd_motion
from hanim_tools.export.x3d_anim import write_x3d_motion

__all__ = ["WRITERS", "ExportOptions", "prepare", "export_clip", "export_to", "skeleton_of"]


@dataclass
class ExportOptions:
    rate: float | None = None  # resample to this rate (Hz)
    start: float | None = None  # seconds of the clip
    end: float | None = None
    tolerance_deg: float = 0.0  # keyframe reduction bound (0: every sample), where the format has keys
    unit: str = "m"  # BVH: m or cm
    x3d_version: str = "4.0"
    mapping: dict[str, str] | None = None  # humanoid joint -> clip joint
    rest: str = "model"  # BVH, glTF: the rest pose written, "model" (its default pose) or "tpose"
    names: str = "hanim"  # BVH, glTF: joint names, "hanim" or "unity" (HumanBodyBones)


def prepare(clip: Clip, h: Humanoid, options: ExportOptions) -> Clip:
    """The clip cut, resampled and put on the humanoid's joints."""
    if options.start is not None or options.end is not None:
        clip = clip.between(options.start, options.end)
    if options.rate:
        clip = clip.resampled(options.rate)
    names, parents, _ = skeleton_of(h)
    return clip.on(names, parents, options.mapping)


def _bvh(clip, h, path, out, o):
    write_bvh(clip, h, out, unit=o.unit, rest=o.rest, names=o.names)


def _x3d(clip, h, path, out, o):
    _humanoid_rest(path, o)
    write_x3d_motion(clip, h, out, version=o.x3d_version, tolerance=np.radians(o.tolerance_deg), title=Path(path).name)


def _usd(clip, h, path, out, o):
    _humanoid_rest(path, o)
    write_usd_motion(clip, h, out, Path(path).suffix.lower().lstrip("."), tolerance=np.radians(o.tolerance_deg))


def _gltf(clip, h, path, out, o):
    write_gltf(clip, h, out, binary=Path(path).suffix.lower() == ".glb", tolerance=np.radians(o.tolerance_deg),
               rest=o.rest, names=o.names)


def _humanoid_rest(path, o) -> None:
    """X3D and USD write the humanoid itself: its default pose and its joints' names."""
    if o.rest != "model" or o.names != "hanim":
        raise HanimError(f"{Path(path).suffix}: the humanoid is written as it is (its default pose, its joint "
                         "names); a T-pose rest and Unity names are for BVH and glTF")


# Motion's writers, by extension: write(clip on the humanoid, humanoid, path, binary stream, options). They are
# the writers of the motion registry (hanim_tools.recording.load.MOTION, beside its readers).
WRITERS = (
    Writer("bvh", (".bvh",), _bvh),
    Writer("x3d", (".x3d",), _x3d),
    Writer("usd", (".usda", ".usdc", ".usd"), _usd),
    Writer("gltf", (".glb", ".gltf"), _gltf),
)
_WRITERS = Registry("motion", [], list(WRITERS))


def export_to(clip: Clip, h: Humanoid, path: str, out, options: ExportOptions | None = None) -> None:
    """``path``'s format for the clip on the humanoid, into the binary stream ``out`` (seekable for USD):
    BVH, X3D and glTF a block of frames at a time (an hour of motion never sits in memory as text), a USD
    crate file with its samples streamed into it. An unknown extension is a one-line error."""
    o = options or ExportOptions()
    _WRITERS.writer(path).write(prepare(clip, h, o), h, path, out, o)


def export_clip(clip: Clip, h: Humanoid, path: str, options: ExportOptions | None = None) -> bytes:
    """The bytes of ``path``'s format for the clip on the (rebased, local layout) humanoid."""
    buf = io.BytesIO()
    export_to(clip, h, path, buf, options)
    return buf.getvalue()

