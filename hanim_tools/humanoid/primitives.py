"""Tessellation of the X3D/VRML97 primitives, for the outputs that cannot carry them (USD) and for
measuring their extent (the rebase ratio rule).

``tessellate(node)`` gives (points (N, 3), coordIndex with -1 after each face)
for Box, Sphere, Cylinder and Cone, centred as ISO/IEC 19775-1 places them
(along +Y), honouring Cylinder's ``side``/``top``/``bottom`` and Cone's
``side``/``bottom`` flags: a part switched off has no faces.
"""

from __future__ import annotations

import numpy as np

from hanim_tools import scene
from hanim_tools.humanoid.model import Appearance, Kept, Mesh

__all__ = ["PRIMITIVES", "tessellate", "kept_mesh"]

PRIMITIVES = ("Box", "Sphere", "Cylinder", "Cone")
_SECTIONS = 16


def _faces_index(faces: list[np.ndarray]) -> np.ndarray:
    if not faces:
        return np.zeros(0, dtype=np.int64)
    f = np.concatenate(faces).astype(np.int64)
    return np.hstack([f, -np.ones((len(f), 1), dtype=np.int64)]).reshape(-1)


def _ring(radius: float, y: float) -> np.ndarray:
    a = np.linspace(0.0, 2 * np.pi, _SECTIONS, endpoint=False)
    # Counter-clockwise seen from +Y, starting at +Z (faces point outward below).
    return np.stack([radius * np.sin(a), np.full(_SECTIONS, y), radius * np.cos(a)], axis=1)


def tessellate(node: scene.Node) -> tuple[np.ndarray, np.ndarray]:
    """(points, coordIndex) of a primitive geometry node; outward faces, counter-clockwise."""
    t = node.type
    k = np.arange(_SECTIONS)
    k1 = (k + 1) % _SECTIONS
    if t == "Box":
        import trimesh  # trimesh takes 0.7 s to import: only a Box or Sphere tessellated pays for it

        m = trimesh.creation.box(extents=node.get("size", (2, 2, 2)))
        return np.asarray(m.vertices, dtype=float), _faces_index([np.asarray(m.faces)])
    if t == "Sphere":
        import trimesh  # as above

        m = trimesh.creation.uv_sphere(radius=float(node.get("radius", 1.0)), count=(12, 12))
        return np.asarray(m.vertices, dtype=float), _faces_index([np.asarray(m.faces)])
    h = float(node.get("height", 2.0))
    if t == "Cylinder":
        r = float(node.get("radius", 1.0))
        top, bottom = _ring(r, h / 2), _ring(r, -h / 2)
        pts = np.vstack([top, bottom, [[0, h / 2, 0], [0, -h / 2, 0]]])
        n = _SECTIONS
        faces = []
        if node.get("side", True):
            faces += [np.stack([k, n + k, n + k1], 1), np.stack([k, n + k1, k1], 1)]
        if node.get("top", True):
            faces.append(np.stack([np.full(n, 2 * n), k, k1], 1))
        if node.get("bottom", True):
            faces.append(np.stack([np.full(n, 2 * n + 1), n + k1, n + k], 1))
        return pts, _faces_index(faces)
    if t == "Cone":
        r = float(node.get("bottomRadius", 1.0))
        bottom = _ring(r, -h / 2)
        pts = np.vstack([bottom, [[0, h / 2, 0], [0, -h / 2, 0]]])
        n = _SECTIONS
        faces = []
        if node.get("side", True):
            faces.append(np.stack([np.full(n, n), k, k1], 1))
        if node.get("bottom", True):
            faces.append(np.stack([np.full(n, n + 1), k1, k], 1))
        return pts, _faces_index(faces)
    raise ValueError(f"{t} is not a primitive")


def kept_mesh(kept: Kept) -> Mesh | None:
    """A kept Shape of a primitive as a tessellated mesh in its segment's frame (with its flags), or None."""
    geom = kept.node.fields.get("geometry") if kept.node.type == "Shape" else None
    if not isinstance(geom, scene.Node) or geom.type not in PRIMITIVES:
        return None
    points, index = tessellate(geom)
    app = kept.node.fields.get("appearance")
    return Mesh("IndexedFaceSet", points @ kept.matrix[:3, :3].T + kept.matrix[:3, 3], index,
                {"solid": bool(geom.get("solid", True))},
                appearance=Appearance(app) if isinstance(app, scene.Node) else None, name=geom.def_name)
