"""The skeleton every motion format writes: the rebased humanoid's joints, parents and offsets, and, for
the formats in metres of their own (BVH, glTF), the rig: the humanoid's own scale and place baked into
metres, an optional T-pose rest, and Unity's bone names.

A clip's root translation is the performer's, in metres; on a humanoid of other proportions it is
scaled by the ratio of the humanoid's hip height to the performer's (:func:`root_track`), so the
humanoid's feet stay where they stand (as retargeting tools scale a root's motion).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hanim_tools import quat
from hanim_tools.errors import HanimError
from hanim_tools.humanoid.bones import humanoid_scale, skeleton_of
from hanim_tools.humanoid.model import Humanoid
from hanim_tools.motion.clip import Clip
from hanim_tools.skeleton import UNITY_BONES, to_hanim11, tpose_rest

__all__ = ["skeleton_of", "Rig", "rig_of", "root_track", "humanoid_scale", "REST_POSES", "BONE_NAMES"]

REST_POSES = ("model", "tpose")
BONE_NAMES = ("hanim", "unity")


@dataclass
class Rig:
    """A humanoid's skeleton in metres: ``offsets`` (J, 3) each joint's from its parent (the root's:
    its place in the world, the humanoid's translation and scale applied), ``rotation`` (4,) the
    humanoid's own rotation (applied to the root), ``scale`` metres per unit of the humanoid, ``rest``
    (J, 4) the rotation each joint's segment has in the written rest pose relative to the model's
    default pose (the identity, or the T-pose's arms), ``names`` as the file names the joints."""

    names: list[str]
    parents: list[int]
    offsets: np.ndarray
    rotation: np.ndarray
    scale: float
    rest: np.ndarray

    def places(self) -> np.ndarray:
        """Each joint's place in the written rest pose (J, 3), metres, world (the root's rotation turning
        everything below it)."""
        world = np.zeros((len(self.names), 3))
        for k, p in enumerate(self.parents):
            world[k] = self.offsets[k] if p < 0 else world[p] + quat.rotate(self.rotation, self.offsets[k])
        return world

    def motion(self, clip: Clip) -> np.ndarray:
        """The clip's joint-local rotations (T, J, 4) for this rig: the humanoid's rotation on the root, and
        each rotation taken relative to the rest pose (``inverse(R_parent) ⊗ q ⊗ R``)."""
        return np.stack([self.joint_motion(clip, k) for k in range(len(self.names))], axis=1)

    def joint_motion(self, clip: Clip, k: int) -> np.ndarray:
        """One joint's rotations (T, 4) of :meth:`motion` (a long take, a joint at a time)."""
        q = clip.rotations[:, k]
        p = self.parents[k]
        if p >= 0 and self.rest[p, 0] < 1.0 - 1e-12:
            q = quat.multiply(quat.conjugate(self.rest[p]), q)
        if self.rest[k, 0] < 1.0 - 1e-12:
            q = quat.multiply(q, self.rest[k])
        if p < 0 and self.rotation[0] < 1.0 - 1e-12:
            q = quat.multiply(self.rotation, q)
        return quat.canonical(q)


def rig_of(h: Humanoid, *, rest: str = "model", names: str = "hanim") -> Rig:
    """The rig of a (rebased, local layout) humanoid: ``rest`` "model" (its default pose) or "tpose" (the
    arms along the side axis, the rest the retargeting tools expect); ``names`` "hanim" or "unity"
    (Unity's HumanBodyBones where a joint maps to one)."""
    if rest not in REST_POSES:
        raise HanimError(f"the rest pose must be one of {', '.join(REST_POSES)}, got {rest!r}")
    if names not in BONE_NAMES:
        raise HanimError(f"joint names must be one of {', '.join(BONE_NAMES)}, got {names!r}")
    joint_names, parents, offsets = skeleton_of(h)
    s = humanoid_scale(h)
    rot = quat.from_axis_angle(np.asarray(h.rotation[:3], dtype=float), float(h.rotation[3])) \
        if h.rotation[3] else quat.identity()
    off = offsets * s
    off[0] = np.asarray(h.translation, dtype=float) + quat.rotate(rot, off[0])
    R = np.tile(quat.identity(), (len(joint_names), 1))
    if rest == "tpose":
        place = np.zeros_like(off)
        for k, p in enumerate(parents):
            place[k] = offsets[k] + (place[p] if p >= 0 else 0.0)
        R = tpose_rest([to_hanim11(n) for n in joint_names], parents, place)
        for k, p in enumerate(parents):  # the offsets below each arm's shoulder turned into the T-pose
            if p >= 0:
                off[k] = quat.rotate(quat.conjugate(R[p]), off[k])
    out_names = list(joint_names)
    if names == "unity":
        out_names = [UNITY_BONES.get(to_hanim11(n), n) for n in joint_names]
        if len(set(out_names)) != len(out_names):
            raise HanimError("the humanoid's joints do not map to distinct Unity bones")
    return Rig(out_names, parents, off, rot, s, R)


def root_track(clip: Clip, h: Humanoid) -> np.ndarray | None:
    """The clip's root translation (T, 3) for this humanoid, metres in the world: scaled by the humanoid's
    hip height over the performer's (``clip.rest_root``), when both are known; None when it has none."""
    if clip.translation is None:
        return None
    ratio = 1.0
    if clip.rest_root is not None and clip.rest_root[1] > 0.1:
        root_h = float(h.root.translation[1]) * humanoid_scale(h) + float(h.translation[1])
        if root_h > 0.01:
            ratio = root_h / float(clip.rest_root[1])
    return np.asarray(clip.translation, dtype=float) * ratio


def root_translation(clip: Clip, h: Humanoid) -> np.ndarray | None:
    """:func:`root_track` in the humanoid's own frame and units (X3D and USD write the humanoid with its
    transform): the root joint's translation (T, 3), its default one added."""
    track = root_track(clip, h)
    if track is None:
        return None
    rot = quat.from_axis_angle(np.asarray(h.rotation[:3], dtype=float), float(h.rotation[3])) \
        if h.rotation[3] else quat.identity()
    return np.asarray(h.root.translation, dtype=float) + quat.rotate(quat.conjugate(rot), track) / humanoid_scale(h)
