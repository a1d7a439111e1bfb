"""The skeleton every motion format writes: the rebased humanoid's joints, parents and offsets."""

from __future__ import annotations

import numpy as np

from hanim_tools.errors import HanimError
from hanim_tools.humanoid.model import Humanoid

__all__ = ["skeleton_of"]


def skeleton_of(h: Humanoid) -> tuple[list[str], list[int], np.ndarray]:
    """Joint names (parents first), parent numbers and each joint's offset from its parent (J, 3),
    of a humanoid in the ``local`` layout."""
    joints = list(h.root.walk())
    index = {id(j): k for k, j in enumerate(joints)}
    if any(np.any(j.center != 0) for j in joints):
        raise HanimError("motion export needs the humanoid in the local layout (joint places as translations)")
    parents = [index[id(j.parent)] if j.parent is not None else -1 for j in joints]
    return [j.name for j in joints], parents, np.array([j.translation for j in joints], dtype=float)
