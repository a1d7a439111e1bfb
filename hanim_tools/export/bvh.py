"""BVH (Biovision Hierarchy) out: the humanoid's skeleton as HIERARCHY, the clip as MOTION.

Offsets are the rebased joint translations in metres (the humanoid's own ``scale`` and
translation applied, :func:`~.skeleton.rig_of`; ``unit`` m or cm); the root has six channels
``Xposition Yposition Zposition Zrotation Xrotation Yrotation`` (its absolute position, walking
with the clip's root translation, then its rotation), every other joint three, ``Zrotation
Xrotation Yrotation``: a joint's rotation is ``Rz(z) · Rx(x) · Ry(y)`` in degrees, applied in its
parent's frame after its offset, which is what an H-Anim joint with no rest rotation does with its
``rotation``. The rest (all channels zero) is the humanoid's default pose, or with ``rest="tpose"``
the T-pose (arms along the side axis) that Blender's, Mixamo's and Unity's retargeting expect.
A leaf joint ends in an ``End Site``: a foot's forward to its toes, any other along its segment to
its farthest point (or 5 cm up when it has none). ``names="unity"`` names the joints as Unity's
HumanBodyBones. One frame per sample at the clip's rate (resample first for uneven times). Y is
up, as in X3D; Blender's importer reads it as is.
"""

from __future__ import annotations

import io
import warnings

import numpy as np

from hanim_tools.humanoid.model import Humanoid
from hanim_tools.motion.clip import Clip
from hanim_tools.export.skeleton import rig_of, root_track
from hanim_tools.humanoid.bones import end_site
from hanim_tools.skeleton import children_of

__all__ = ["to_bvh", "write_bvh", "ROTATION_ORDER"]

ROTATION_ORDER = "ZXY"  # the channel order, and scipy's intrinsic sequence for it


def _num(v: float) -> str:
    text = f"{v:.6f}".rstrip("0").rstrip(".")
    return "0" if text in ("-0", "") else text


def euler_degrees(q: np.ndarray) -> np.ndarray:
    """(..., 4) w, x, y, z quaternions as (..., 3) Z, X, Y angles in degrees (intrinsic Z-X-Y)."""
    # scipy's import costs 0.2 s and 36 MB: only a BVH export pays for it, not every hanim-export.
    from scipy.spatial.transform import Rotation

    flat = np.asarray(q, dtype=float).reshape(-1, 4)
    with warnings.catch_warnings():
        # At gimbal lock (X at +-90 degrees) scipy sets the last angle to 0 and warns: the angles still
        # give the rotation exactly, which is all BVH needs, so the warning is not the user's concern.
        warnings.filterwarnings("ignore", message="Gimbal lock detected", category=UserWarning)
        e = Rotation.from_quat(flat[:, [1, 2, 3, 0]]).as_euler(ROTATION_ORDER, degrees=True)
    return e.reshape(*np.shape(q)[:-1], 3)


BLOCK = 20_000  # frames written at a time: an hour at 100 Hz never sits in memory as text


def to_bvh(clip: Clip, h: Humanoid, *, unit: str = "m", rest: str = "model", names: str = "hanim") -> bytes:
    out = io.BytesIO()
    write_bvh(clip, h, out, unit=unit, rest=rest, names=names)
    return out.getvalue()


def write_bvh(clip: Clip, h: Humanoid, out, *, unit: str = "m", rest: str = "model", names: str = "hanim") -> None:
    """The BVH file into a binary stream, the MOTION a block of frames at a time."""
    rig = rig_of(h, rest=rest, names=names)
    parents, offsets = rig.parents, rig.offsets
    scale = {"m": 1.0, "cm": 100.0}[unit]
    children = children_of(parents)
    joints = list(h.root.walk())
    lines: list[str] = ["HIERARCHY"]

    def emit(k: int, depth: int) -> None:
        pad = "  " * depth
        head = "ROOT" if parents[k] < 0 else "JOINT"
        lines.append(f"{pad}{head} {rig.names[k]}")
        lines.append(f"{pad}{{")
        lines.append(f"{pad}  OFFSET {' '.join(_num(v * scale) for v in offsets[k])}")
        if parents[k] < 0:
            lines.append(f"{pad}  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation")
        else:
            lines.append(f"{pad}  CHANNELS 3 Zrotation Xrotation Yrotation")
        for c in children[k]:
            emit(c, depth + 1)
        if not children[k]:
            lines.append(f"{pad}  End Site")
            lines.append(f"{pad}  {{")
            lines.append(f"{pad}    OFFSET {' '.join(_num(v * scale) for v in end_site(joints[k], rig.rest[k], rig.scale))}")
            lines.append(f"{pad}  }}")
        lines.append(f"{pad}}}")

    order: list[int] = []

    def visit(k: int) -> None:
        order.append(k)
        for c in children[k]:
            visit(c)

    emit(0, 0)
    visit(0)
    lines += ["MOTION", f"Frames: {clip.frames}", f"Frame Time: {1.0 / clip.rate:.6f}"]
    out.write(("\n".join(lines) + "\n").encode("ascii"))
    track = root_track(clip, h)
    # One row per frame: the root's position, then each joint's Z, X, Y angles in hierarchy order;
    # written by numpy, a block at a time.
    for a in range(0, clip.frames, BLOCK):
        part = clip.block(a, a + BLOCK)
        angles = euler_degrees(rig.motion(part))  # (T, J, 3)
        root_pos = np.tile(offsets[0], (part.frames, 1))
        if track is not None:
            root_pos = root_pos + track[a:a + BLOCK]
        table = np.concatenate([root_pos * scale, angles[:, order].reshape(part.frames, -1)], axis=1)
        table[np.abs(table) < 5e-7] = 0.0  # no "-0.000000"
        np.savetxt(out, table, fmt="%.6f", delimiter=" ")
