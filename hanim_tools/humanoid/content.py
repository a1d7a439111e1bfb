"""A segment's content, read from the scene graph: point geometry baked into meshes in the segment's
frame, everything else kept as the scene has it (see :func:`SegmentContent.geometry`)."""

from __future__ import annotations

from typing import Callable

import numpy as np

from hanim_tools import scene
from hanim_tools.errors import HumanoidError
from hanim_tools.humanoid.model import Appearance, Kept, Mesh, Site, _apply, transform_matrix
from hanim_tools.humanoid.primitives import PRIMITIVES, tessellate

__all__ = ["SegmentContent", "node_matrix", "role", "MAX_SHAPES", "KEEP_SHAPES", "KEEP_TOTAL", "POINT_GEOMETRY",
           "FACE_SETS", "face_index"]

MAX_SHAPES = 200_000  # shape instances expanded into meshes, or distinct placements measured; more is refused
KEEP_SHAPES = 1_000  # a shared (DEF/USE) group standing for more shape instances is kept, not expanded
KEEP_TOTAL = 20_000  # in a segment whose content expands to more, every shared group is kept
_GROUPS = ("Group", "Transform", "Billboard", "Collision", "Anchor")  # what measurement walks through
_FLATTEN = ("Group", "Transform")  # what is expanded into meshes; other grouping nodes keep their behaviour
# X3D's triangle and quad sets: faces given by ``index`` (or by the order of their points), read as
# faces and written back as they came (their own fields; no coordIndex).
FACE_SETS = ("IndexedTriangleSet", "TriangleSet", "IndexedTriangleFanSet", "IndexedTriangleStripSet",
             "TriangleFanSet", "TriangleStripSet", "IndexedQuadSet", "QuadSet")
POINT_GEOMETRY = ("IndexedFaceSet", "IndexedLineSet", "PointSet", *FACE_SETS)  # rebased as points; other geometry kept
_POINT_GEOMETRY = POINT_GEOMETRY


def face_index(kind: str, geom: scene.Node, n_points: int) -> np.ndarray:
    """The faces of a triangle or quad set as a -1 separated coordIndex (fans and strips in triangles,
    strips' every other triangle turned so that all keep the set's winding)."""
    indexed = kind.startswith("Indexed")
    given = geom.get("index")
    idx = (np.asarray(given if given is not None else [], dtype=np.int64).reshape(-1) if indexed
           else np.arange(n_points))
    if kind in ("IndexedTriangleSet", "TriangleSet", "IndexedQuadSet", "QuadSet"):
        k = 4 if "Quad" in kind else 3
        idx = idx[: len(idx) - len(idx) % k].reshape(-1, k)
        return np.concatenate([idx, np.full((len(idx), 1), -1)], axis=1).reshape(-1)
    if indexed:  # fans or strips separated by -1
        runs, cur = [], []
        for v in idx.tolist():
            if v == -1:
                runs.append(cur)
                cur = []
            else:
                cur.append(v)
        runs.append(cur)
    else:
        given = geom.get("fanCount" if "Fan" in kind else "stripCount")
        counts, left = [], n_points
        # each count is of the points still unused: a count of 2^31-1 built a list of 2^31 ints (a
        # MemoryError after a minute); past the points there is nothing to draw
        for c in (given if given is not None else []):
            c = max(0, min(int(c), left))
            if c == 0:
                break
            counts.append(c)
            left -= c
        starts = np.cumsum([0, *counts[:-1]]) if counts else []
        runs = [list(range(a, a + c)) for a, c in zip(starts, counts)]
    tris: list[tuple[int, int, int]] = []
    fan = "Fan" in kind
    for run in runs:
        for i in range(2, len(run)):
            if fan:
                tris.append((run[0], run[i - 1], run[i]))
            elif i % 2 == 0:
                tris.append((run[i - 2], run[i - 1], run[i]))
            else:
                tris.append((run[i - 1], run[i - 2], run[i]))
    out = np.full((len(tris), 4), -1, dtype=np.int64)
    if tris:
        out[:, :3] = tris
    return out.reshape(-1)


_ROLES = {"Humanoid", "Joint", "Segment", "Site", "Displacer"}


def role(node: scene.Node) -> str | None:
    """'Humanoid', 'Joint', 'Segment', 'Site' or 'Displacer' for H-Anim nodes, else None.

    Recognises H-Anim 1.1 PROTO names, ``HAnim``-prefixed PROTO names and
    the native X3D ``HAnim*`` node types.
    """
    t = node.type
    if t.startswith("HAnim"):
        t = t[5:]
    return t if t in _ROLES else None


def _rot(value) -> tuple:
    if value is None:
        return (0.0, 0.0, 1.0, 0.0)
    return tuple(float(x) for x in value)


def node_matrix(node: scene.Node) -> np.ndarray:
    """A Transform's (or H-Anim node's) matrix by the X3D Transform rule."""
    return transform_matrix(
        node.get("translation", (0, 0, 0)), _rot(node.get("rotation")), node.get("scale", (1, 1, 1)),
        _rot(node.get("scaleOrientation")), node.get("center", (0, 0, 0)),
    )


_node_matrix = node_matrix


class SegmentContent:
    """The meshes and kept content of segments, with the counts that bound them over the whole humanoid.
    ``site(node, matrix)`` makes a Site met under a segment's Transforms."""

    def __init__(self, graph: scene.Scene, site: Callable[[scene.Node, np.ndarray], Site]) -> None:
        self.scene = graph
        self._site = site
        self.expanded: dict[tuple, tuple] = {}  # (grouping node, transform) -> (its meshes, its kept content, the segment list it went to)
        self.shapes = 0  # shape instances so far, DEF/USE expanded
        self.kept: list[Kept] = []  # the current segment's kept content (see geometry)
        self.sites: list[Site] = []  # the current segment's sites found under its Transforms
        self.keep_shared = False  # the current segment expands past KEEP_TOTAL: keep all its shared groups
        self.kept_kinds: dict[str, int] = {}  # node types kept as they are, with counts (for the report)
        self._refs: dict[int, int] | None = None  # references to each node in the scene
        self._instances: dict[int, int] = {}  # shape instances a node stands for
        self._appearances: dict[int, Appearance] = {}

    def into(self, kept: list[Kept], sites: list[Site], keep_shared: bool) -> None:
        """Where the content read next goes: this segment's kept content and sites."""
        self.kept, self.sites, self.keep_shared = kept, sites, keep_shared

    def geometry(self, node: scene.Node, M: np.ndarray, owner: str) -> list[Mesh]:
        """Meshes of a segment's child, baked into the owner's frame; what is not point geometry is kept.

        Group and Transform are expanded, and shapes of point geometry
        (IndexedFaceSet, IndexedLineSet, PointSet) become meshes, which the
        rebase measures and shifts. Everything else stays as the scene has it,
        placed by the transform above it (:class:`~hanim_tools.humanoid.model.Kept`):
        primitives, Text and other geometry, Inline, Billboard, LOD, Switch,
        Anchor, sensors, lights, sounds. So does a large DEF/USE group.

        A grouping node met again (DEF/USE) under the same transform gives the
        meshes it gave before, so shared content costs its size once; the shapes
        it expands to are counted against :data:`MAX_SHAPES`.
        """
        t = node.type
        if t in _FLATTEN:
            if self.references(node) > 1 and (self.keep_shared or self.instances(node) > KEEP_SHAPES):
                self.keep(node, M, owner)
                return []
            if t == "Transform":
                M = M @ _node_matrix(node)
            key = (id(node), M.tobytes())
            got = self.expanded.get(key)
            if got is not None:  # met again: its shapes count once more
                out, kept, segment = got
                self._count(node, len(out))
                if segment is not self.kept:  # in another segment (a limb USEd by its mirror): its kept content too
                    for k in kept:
                        self.kept.append(Kept(k.node, k.matrix.copy(), k.points, k.shapes))
                        self.kept_kinds[k.node.type] = self.kept_kinds.get(k.node.type, 0) + 1
                return out
            first = len(self.kept)
            out = []
            for c in node.get("children") or []:
                out.extend(self.geometry(c, M, owner))
            self.expanded[key] = (out, self.kept[first:], self.kept)
            return out
        if role(node) == "Site":  # a Site under the segment's Transforms: a site of the segment, placed
            self.sites.append(self._site(node, M))
            return []
        if t == "Shape":
            geom = node.get("geometry")
            if isinstance(geom, scene.Node) and geom.type not in _POINT_GEOMETRY:
                self.keep(node, M, owner)
                return []
            self._count(node, 1)
            mesh = self.shape(node, M, owner)
            return [] if mesh is None else [mesh]
        self.keep(node, M, owner)
        return []

    def keep(self, node: scene.Node, M: np.ndarray, owner: str) -> None:
        self.kept.append(Kept(node, M.copy(), self.placed_points(node, M, owner), self.instances(node)))
        self.kept_kinds[node.type] = self.kept_kinds.get(node.type, 0) + 1

    def references(self, node: scene.Node) -> int:
        """How many fields in the scene hold this node (DEF/USE sharing makes it more than one)."""
        if self._refs is None:
            refs: dict[int, int] = {}
            for n in self.scene.walk():
                for value in n.fields.values():
                    for v in (value if isinstance(value, list) else [value]):
                        if isinstance(v, scene.Node):
                            refs[id(v)] = refs.get(id(v), 0) + 1
            self._refs = refs
        return self._refs.get(id(node), 0)

    def instances(self, node: scene.Node) -> int:
        """The shape instances ``node`` stands for, DEF/USE expanded (memoized: linear in the scene)."""
        got = self._instances.get(id(node))
        if got is None:
            t = node.type
            if t == "Shape":
                got = 1
            elif t in _GROUPS:
                got = sum(self.instances(c) for c in node.get("children") or [] if isinstance(c, scene.Node))
            elif t == "Switch":
                choice, which = node.get("choice") or [], int(node.get("whichChoice", -1))
                got = self.instances(choice[which]) if 0 <= which < len(choice) else 0
            elif t == "LOD":
                levels = node.get("level") or []
                got = self.instances(levels[0]) if levels else 0
            else:
                got = 0
            self._instances[id(node)] = got
        return got

    def placed_points(self, node: scene.Node, M: np.ndarray, owner: str) -> np.ndarray:
        """The vertex positions of ``node``'s geometry under ``M``, each distinct placement once.

        A shared subtree met again under the same transform adds nothing, so
        this is linear in the distinct placements; more than MAX_SHAPES of them
        is refused.
        """
        seen: set[tuple] = set()
        out: list[np.ndarray] = []
        stack = [(node, M)]
        while stack:
            n, m = stack.pop()
            key = (id(n), m.tobytes())
            if key in seen:
                continue
            seen.add(key)
            if len(seen) > MAX_SHAPES:
                raise HumanoidError(f"{self.scene.filename}:{node.line}: {node.type} {node.def_name or ''} has "
                                    f"more than {MAX_SHAPES} distinct placements of its shapes; refused")
            t = n.type
            if t in _GROUPS:
                if t == "Transform":
                    m = m @ _node_matrix(n)
                stack.extend((c, m) for c in n.get("children") or [] if isinstance(c, scene.Node))
            elif t == "Switch":
                choice, which = n.get("choice") or [], int(n.get("whichChoice", -1))
                if 0 <= which < len(choice):
                    stack.append((choice[which], m))
            elif t == "LOD":
                levels = n.get("level") or []
                if levels:
                    stack.append((levels[0], m))
            elif t == "Shape":
                geom = n.get("geometry")
                if not isinstance(geom, scene.Node):
                    continue
                if geom.type in _POINT_GEOMETRY:
                    mesh = self.shape(n, m, owner)
                    if mesh is not None:
                        out.append(mesh.points)
                elif geom.type in PRIMITIVES:
                    out.append(_apply(m, tessellate(geom)[0]))
                elif isinstance(geom.get("coord"), scene.Node):
                    coord = geom.get("coord")
                    out.append(_apply(m, np.asarray(coord.get("point", np.zeros((0, 3))), float).reshape(-1, 3)))
        pts = np.concatenate(out) if out else np.zeros((0, 3))
        return np.unique(pts, axis=0) if len(pts) else pts

    def _count(self, node: scene.Node, n: int) -> None:
        self.shapes += n
        if self.shapes > MAX_SHAPES:
            raise HumanoidError(f"{self.scene.filename}:{node.line}: DEF/USE sharing expands the humanoid to "
                                f"more than {MAX_SHAPES} shapes; refused")

    def shape(self, node: scene.Node, M: np.ndarray, owner: str) -> Mesh | None:
        geom = node.get("geometry")
        app = node.get("appearance")
        appearance = self.appearance(app) if isinstance(app, scene.Node) else None
        if geom is None:
            return None
        kind = geom.type
        if kind in _POINT_GEOMETRY:
            coord = geom.get("coord")
            if coord is None:
                return None
            points = np.asarray(coord.get("point", np.zeros((0, 3))), dtype=float).reshape(-1, 3)
            if kind in FACE_SETS:
                index = face_index(kind, geom, len(points))
            else:
                index = np.asarray(geom.get("coordIndex", np.zeros(0, dtype=np.int64)), dtype=np.int64).reshape(-1)
            if index.size and (index.max() >= len(points) or index.min() < -1):
                raise HumanoidError(
                    f"{self.scene.filename}:{geom.line}: {'index' if kind in FACE_SETS else 'coordIndex'} of "
                    f"{kind} in segment {owner} refers to vertex {int(index.max())} but Coordinate has "
                    f"{len(points)} points")
            fields = {k: v for k, v in geom.fields.items()
                      if k not in ("coord", "coordIndex", "normal", "texCoord", "color")}
        else:
            raise HumanoidError(
                f"{self.scene.filename}:{geom.line}: {kind} geometry in segment {owner} "
                "is not supported (use IndexedFaceSet, a triangle or quad set, IndexedLineSet, PointSet or a primitive)")
        pts = _apply(M, points)
        normals = tex = colors = None
        if geom.type == kind:
            nnode = geom.get("normal")
            if isinstance(nnode, scene.Node):
                normals = np.asarray(nnode.get("vector", np.zeros((0, 3))), dtype=float).reshape(-1, 3)
                if not np.array_equal(M, np.eye(4)):
                    normals = normals @ np.linalg.inv(M[:3, :3])
                    lengths = np.linalg.norm(normals, axis=1, keepdims=True)
                    normals = normals / np.where(lengths == 0, 1, lengths)
            tnode = geom.get("texCoord")
            if isinstance(tnode, scene.Node):
                tex = np.asarray(tnode.get("point", np.zeros((0, 2))), dtype=float).reshape(-1, 2)
            cnode = geom.get("color")
            if isinstance(cnode, scene.Node):
                colors = np.asarray(cnode.get("color", np.zeros((0, 3))), dtype=float).reshape(-1, 3)
        coord = geom.get("coord")
        return Mesh(kind, pts, index, fields, normals, tex, colors, appearance,
                    name=geom.def_name, key=(id(geom), M.tobytes()),
                    coord_id=id(coord) if isinstance(coord, scene.Node) and np.array_equal(M, np.eye(4)) else None)

    def appearance(self, node: scene.Node) -> Appearance:
        if id(node) not in self._appearances:
            self._appearances[id(node)] = Appearance(node)
        return self._appearances[id(node)]
