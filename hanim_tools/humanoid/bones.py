"""A humanoid's bones as the motion formats and the retargeter see them: its skeleton (names, parents,
offsets), the metres of its own frame, and where a leaf joint's bone points.

Of a humanoid rebased in the ``local`` layout (each joint's place is its translation, no rest rotations),
so a joint-local rotation means the same in every format. Quaternions (w, x, y, z).
"""

from __future__ import annotations

import numpy as np

from hanim_tools import quat
from hanim_tools.errors import HanimError
from hanim_tools.humanoid.model import Humanoid

__all__ = ["skeleton_of", "humanoid_scale", "end_site"]


def skeleton_of(h: Humanoid) -> tuple[list[str], list[int], np.ndarray]:
    """Joint names (parents first), parent numbers and each joint's offset from its parent (J, 3),
    of a humanoid in the ``local`` layout, in its own units."""
    joints = list(h.root.walk())
    index = {id(j): k for k, j in enumerate(joints)}
    if any(np.any(j.center != 0) for j in joints):
        raise HanimError("motion export needs the humanoid in the local layout (joint places as translations)")
    parents = [index[id(j.parent)] if j.parent is not None else -1 for j in joints]
    return [j.name for j in joints], parents, np.array([j.translation for j in joints], dtype=float)


def humanoid_scale(h: Humanoid) -> float:
    """Metres per unit of the humanoid's own frame: its ``scale`` (the mean, when it is not uniform)."""
    s = np.asarray(h.scale, dtype=float)
    return float(np.mean(np.abs(s))) if np.all(s != 0) else 1.0


_FEET = ("ankle", "talocrural", "subtalar", "midtarsal", "tarsometatarsal", "metatarsophalangeal",
         "tarsal_interphalangeal", "foot")


def end_site(joint, rest: np.ndarray, scale: float) -> np.ndarray:
    """A leaf joint's End Site offset (metres, its rest frame): a foot forward to its toes (its
    segment's most forward point), any other joint to its segment's farthest point; 5 cm up without one."""
    seg = joint.segment
    if seg is not None and seg.vertex_count:
        pts = np.asarray(seg.points, dtype=float)
        if any(f in joint.name for f in _FEET):
            far = pts[np.argmax(pts[:, 2])]
        else:
            far = pts[np.argmax(np.linalg.norm(pts, axis=1))]
        if np.linalg.norm(far) > 1e-6:
            return quat.rotate(quat.conjugate(rest), far * scale)
    return np.array([0.0, 0.05, 0.0])
