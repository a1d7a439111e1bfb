"""The H-Anim model and its extraction from a VRML97 scene graph.

The model (ISO/IEC 19774-1 concepts) is a tree of :class:`Joint` objects,
each with at most one :class:`Segment` holding :class:`Mesh` geometry and
:class:`Site` objects. Vertex arrays are ``(N, 3)`` float64 in metres.

:func:`from_scene` finds the humanoid in a parsed VRML97 scene — H-Anim 1.1
PROTO instances (``Humanoid``/``Joint``/``Segment``/``Site``, also with an
``HAnim`` prefix) or X3D-style ``HAnim*`` nodes in VRML syntax — walks
``humanoidBody`` (1.1) or ``skeleton`` (2.0), and returns a
:class:`Humanoid` as authored: each joint's center, translation and rotation,
and each segment's geometry in its joint's frame (Transforms inside a
segment are applied to the vertices). :func:`baked` turns that into the
**humanoid frame** (the frame of the Humanoid node's children) with every
joint transform applied to the vertices, which is where the rebase step
measures. For H-Anim 1.1 files such as AndyLow and Nancy, whose joints set
only centers, the two are the same.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any, Iterator

import numpy as np

from . import vrml
from .errors import HumanoidError

__all__ = [
    "baked",
    "Appearance",
    "Mesh",
    "Site",
    "Segment",
    "Skin",
    "Joint",
    "Humanoid",
    "from_scene",
    "transform_matrix",
    "rotation_matrix",
    "role",
]

log = logging.getLogger(__name__)

IDENTITY_ROTATION = (0.0, 0.0, 1.0, 0.0)


def rotation_matrix(rotation) -> np.ndarray:
    """3x3 matrix of an SFRotation (x, y, z, angle); a zero axis is the identity."""
    x, y, z, a = (float(v) for v in rotation)
    n = np.sqrt(x * x + y * y + z * z)
    if n == 0.0 or a == 0.0:
        return np.eye(3)
    x, y, z = x / n, y / n, z / n
    c, s = np.cos(a), np.sin(a)
    C = 1.0 - c
    return np.array(
        [
            [c + x * x * C, x * y * C - z * s, x * z * C + y * s],
            [y * x * C + z * s, c + y * y * C, y * z * C - x * s],
            [z * x * C - y * s, z * y * C + x * s, c + z * z * C],
        ]
    )


def transform_matrix(translation=(0, 0, 0), rotation=IDENTITY_ROTATION, scale=(1, 1, 1),
                     scale_orientation=IDENTITY_ROTATION, center=(0, 0, 0)) -> np.ndarray:
    """4x4 matrix of an X3D/VRML Transform: T * C * R * SR * S * -SR * -C.

    ISO/IEC 14772-1 6.52 (Transform); the same composition serves HAnimJoint,
    HAnimSite and HAnimHumanoid.
    """
    M = np.eye(4)
    R = rotation_matrix(rotation)
    SR = rotation_matrix(scale_orientation)
    L = R @ SR @ np.diag(np.asarray(scale, dtype=float)) @ SR.T
    c = np.asarray(center, dtype=float)
    M[:3, :3] = L
    M[:3, 3] = np.asarray(translation, dtype=float) + c - L @ c
    return M


def _apply(M: np.ndarray, points: np.ndarray) -> np.ndarray:
    if np.array_equal(M, np.eye(4)):
        return points
    return points @ M[:3, :3].T + M[:3, 3]


@dataclass(eq=False)
class Appearance:
    """An Appearance node kept as a generic node; shared by object identity."""

    node: vrml.Node


@dataclass(eq=False)
class Mesh:
    """One Shape's geometry: an IndexedFaceSet, IndexedLineSet or PointSet.

    ``points`` (N, 3) are in the frame of the segment that holds the mesh.
    ``fields`` keeps the geometry's other fields (ccw, solid, creaseAngle,
    normalIndex, texCoordIndex, ...) as parsed. ``normals`` (M, 3),
    ``tex_coords`` (T, 2) and ``colors`` (C, 3) are optional. ``key``
    identifies the source geometry and its baked transform, so meshes that
    were one DEF/USE geometry can be written shared again.
    """

    kind: str
    points: np.ndarray
    coord_index: np.ndarray
    fields: dict[str, Any] = field(default_factory=dict)
    normals: np.ndarray | None = None
    tex_coords: np.ndarray | None = None
    colors: np.ndarray | None = None
    appearance: Appearance | None = None
    name: str | None = None
    key: tuple | None = None
    coord_id: int | None = None  # identity of the source Coordinate node
    shares_coord: bool = False  # its Coordinate is its segment's coord (the displacers move it)

    def replaced(self, points: np.ndarray, normals: np.ndarray | None, key_extra: bytes) -> Mesh:
        key = None if self.key is None else (*self.key, key_extra)
        return Mesh(self.kind, points, self.coord_index, dict(self.fields), normals, self.tex_coords, self.colors,
                    self.appearance, self.name, key, self.coord_id, self.shares_coord)

    def shifted(self, offset: np.ndarray) -> Mesh:
        """A copy whose points are moved by ``offset`` (3,), metres."""
        offset = np.asarray(offset, dtype=float)
        return self.replaced(self.points + offset, self.normals, offset.tobytes())


@dataclass(eq=False)
class Site:
    """An H-Anim Site: a named location (and orientation) on a segment."""

    name: str
    translation: np.ndarray = field(default_factory=lambda: np.zeros(3))
    rotation: tuple = IDENTITY_ROTATION
    children: list[vrml.Node] = field(default_factory=list)
    def_name: str | None = None


@dataclass(eq=False)
class Segment:
    """A segment: its meshes and sites and, for displacers (morph targets), its own
    ``coord`` points (N, 3) that the displacers' coordIndex refer to."""

    name: str
    meshes: list[Mesh] = field(default_factory=list)
    sites: list[Site] = field(default_factory=list)
    mass: float = 0.0
    center_of_mass: np.ndarray = field(default_factory=lambda: np.zeros(3))
    coord: np.ndarray | None = None
    coord_name: str | None = None
    displacers: list[vrml.Node] = field(default_factory=list)

    def moved(self, M: np.ndarray, meshes: list[Mesh], sites: list[Site]) -> Segment:
        """A copy with new meshes and sites, its coord points and center of mass moved by the 4x4 ``M``."""
        coord = None if self.coord is None else _apply(M, self.coord)
        return Segment(self.name, meshes, sites, self.mass, _apply(M, self.center_of_mass[None])[0],
                       coord, self.coord_name, self.displacers)

    @property
    def points(self) -> np.ndarray:
        """All mesh points of the segment, (N, 3)."""
        arrays = [m.points for m in self.meshes]
        return np.concatenate(arrays) if arrays else np.zeros((0, 3))

    @property
    def vertex_count(self) -> int:
        return sum(len(m.points) for m in self.meshes)


@dataclass(eq=False)
class Skin:
    """A skinned humanoid's skin: shapes sharing one coordinate set, deformed by the joints.

    ``points`` (N, 3) are in the humanoid frame at the default pose (X3D's
    ``skinCoord``); each mesh in ``meshes`` indexes them. The weights live on
    the joints (``skin_index``, ``skin_weight``).
    """

    points: np.ndarray
    meshes: list[Mesh] = field(default_factory=list)
    name: str | None = None
    normals: np.ndarray | None = None


@dataclass(eq=False)
class Joint:
    """An H-Anim Joint. ``center`` and ``translation`` are in the parent's frame."""

    name: str
    center: np.ndarray = field(default_factory=lambda: np.zeros(3))
    translation: np.ndarray = field(default_factory=lambda: np.zeros(3))
    rotation: tuple = IDENTITY_ROTATION
    scale: tuple = (1.0, 1.0, 1.0)
    scale_orientation: tuple = IDENTITY_ROTATION
    llimit: list[float] = field(default_factory=list)
    ulimit: list[float] = field(default_factory=list)
    limit_orientation: tuple = IDENTITY_ROTATION
    stiffness: list[float] = field(default_factory=list)
    segment: Segment | None = None
    children: list[Joint] = field(default_factory=list)
    parent: Joint | None = None
    has_center: bool = False  # the source set a center (pivot=center uses it)
    skin_index: np.ndarray | None = None  # skinCoordIndex: skin vertices this joint moves
    skin_weight: np.ndarray | None = None  # skinCoordWeight: their weights

    def matrix(self) -> np.ndarray:
        """This joint's local 4x4 transform in its parent's frame."""
        return transform_matrix(self.translation, self.rotation, self.scale,
                                self.scale_orientation, self.center)

    def walk(self) -> Iterator[Joint]:
        """This joint and its descendants, depth first, children in order."""
        stack = [self]
        while stack:
            j = stack.pop()
            yield j
            stack.extend(reversed(j.children))


@dataclass(eq=False)
class Humanoid:
    """An H-Anim humanoid: a joint tree with segments, sites and viewpoints."""

    name: str
    root: Joint
    version: str = "2.0"
    info: list[str] = field(default_factory=list)
    translation: np.ndarray = field(default_factory=lambda: np.zeros(3))
    rotation: tuple = IDENTITY_ROTATION
    scale: tuple = (1.0, 1.0, 1.0)
    scale_orientation: tuple = IDENTITY_ROTATION
    center: np.ndarray = field(default_factory=lambda: np.zeros(3))
    view_sites: list[Site] = field(default_factory=list)
    source: str = ""
    warnings: list[str] = field(default_factory=list)
    order: list[str] | None = None  # the joints list order, when it is not depth first
    skin: Skin | None = None

    def joints(self) -> list[Joint]:
        """Every joint, in the order of the humanoid's ``joints`` list."""
        tree = list(self.root.walk())
        if self.order is None:
            return tree
        by_name = {j.name: j for j in tree}
        ordered = [by_name[n] for n in self.order if n in by_name]
        rest = [j for j in tree if j.name not in set(self.order)]
        return ordered + rest

    def joint(self, name: str) -> Joint:
        for j in self.root.walk():
            if j.name == name:
                return j
        raise KeyError(name)

    def world_matrices(self, rotations: dict[str, Any] | None = None) -> dict[str, np.ndarray]:
        """Each joint's 4x4 matrix from its frame to the humanoid frame.

        ``rotations`` overrides joint rotations by name (SFRotation tuples),
        which poses the skeleton; joints not named keep their own rotation.
        """
        rotations = rotations or {}
        out: dict[str, np.ndarray] = {}
        stack: list[tuple[Joint, np.ndarray]] = [(self.root, np.eye(4))]
        while stack:
            j, parent = stack.pop()
            rot = rotations.get(j.name, j.rotation)
            M = parent @ transform_matrix(j.translation, rot, j.scale, j.scale_orientation, j.center)
            out[j.name] = M
            stack.extend((c, M) for c in j.children)
        return out

    def world_points(self, rotations: dict[str, Any] | None = None) -> dict[str, np.ndarray]:
        """Each segment's points placed in the humanoid frame through its joint chain."""
        mats = self.world_matrices(rotations)
        return {
            j.name: _apply(mats[j.name], j.segment.points)
            for j in self.root.walk()
            if j.segment is not None
        }


# --------------------------------------------------------------------------
# Extraction from a VRML97 scene.

_ROLES = {"Humanoid", "Joint", "Segment", "Site", "Displacer"}


def role(node: vrml.Node) -> str | None:
    """'Humanoid', 'Joint', 'Segment', 'Site' or 'Displacer' for H-Anim nodes, else None.

    Recognises H-Anim 1.1 PROTO names, ``HAnim``-prefixed PROTO names and
    the native X3D ``HAnim*`` node types.
    """
    t = node.type
    if t.startswith("HAnim"):
        t = t[5:]
    return t if t in _ROLES else None


def _vec3(value, default=(0.0, 0.0, 0.0)) -> np.ndarray:
    if value is None or isinstance(value, vrml.IsLink):
        value = default
    arr = np.asarray(value, dtype=float).reshape(-1)
    if arr.size != 3:
        raise HumanoidError(f"expected 3 numbers, got {arr.size}")
    return arr


def _rot(value) -> tuple:
    if value is None or isinstance(value, vrml.IsLink):
        return IDENTITY_ROTATION
    return tuple(float(v) for v in np.asarray(value, dtype=float).reshape(-1)[:4])


def _floats(value) -> list[float]:
    if value is None:
        return []
    return [float(v) for v in np.asarray(value, dtype=float).reshape(-1)]


def _node_matrix(node: vrml.Node) -> np.ndarray:
    return transform_matrix(
        node.get("translation", (0, 0, 0)), _rot(node.get("rotation")), node.get("scale", (1, 1, 1)),
        _rot(node.get("scaleOrientation")), node.get("center", (0, 0, 0)),
    )


class _Extractor:
    def __init__(self, scene: vrml.Scene) -> None:
        self.scene = scene
        self.warnings: list[str] = []
        self.seen_joints: set[int] = set()

    def warn(self, node: vrml.Node | None, message: str) -> None:
        where = f"{self.scene.filename}:{node.line}: " if node is not None else f"{self.scene.filename}: "
        text = where + message
        self.warnings.append(text)
        log.warning(text)

    def humanoid(self) -> Humanoid:
        found = [n for n in self.scene.walk() if role(n) == "Humanoid"]
        if not found:
            raise HumanoidError(
                f"{self.scene.filename}: no H-Anim Humanoid found "
                "(expected a Humanoid/HAnimHumanoid node or PROTO instance)"
            )
        if len(found) > 1:
            self.warn(found[1], f"{len(found)} humanoids in the file; using the first")
        h = found[0]
        body = h.get("skeleton") or h.get("humanoidBody") or []
        roots = [self.joint_tree(n, None) for n in self.joint_roots(body, h)]
        roots = [r for r in roots if r is not None]
        if not roots:
            raise HumanoidError(f"{self.scene.filename}:{h.line}: humanoid has no joints "
                                "in its humanoidBody/skeleton")
        if len(roots) > 1:
            names = ", ".join(r.name for r in roots)
            raise HumanoidError(f"{self.scene.filename}:{h.line}: humanoid has {len(roots)} "
                                f"root joints ({names}); expected one")
        name = h.get("name") or h.def_name or "humanoid"
        order = [j.get("name") for j in (h.get("joints") or []) if isinstance(j, vrml.Node)]
        human = Humanoid(
            name=str(name),
            root=roots[0],
            version=str(h.get("version") or ""),
            info=list(h.get("info") or []),
            translation=_vec3(h.get("translation")),
            rotation=_rot(h.get("rotation")),
            scale=tuple(_vec3(h.get("scale"), (1, 1, 1))),
            scale_orientation=_rot(h.get("scaleOrientation")),
            center=_vec3(h.get("center")),
            source=self.scene.filename,
            order=[n for n in order if n] or None,
        )
        for i, v in enumerate(h.get("viewpoints") or []):
            human.view_sites.append(self.view_site(v, i))
        human.skin = self.skin(h)
        listed = {j.name for j in human.root.walk()}
        missing = [n for n in (human.order or []) if n not in listed]
        if missing:
            self.warn(h, f"joints list names joints not in the skeleton: {', '.join(missing)}")
        human.warnings = self.warnings
        return human

    def skin(self, h: vrml.Node) -> Skin | None:
        """The skin of a skinned humanoid: skinCoord, the skin shapes that use it, skinNormal."""
        coord = h.get("skinCoord")
        shapes = h.get("skin") or []
        if coord is None and not shapes:
            return None
        if coord is None:
            self.warn(h, "humanoid has skin shapes but no skinCoord; the skin is not carried over")
            return None
        points = np.asarray(coord.get("point", np.zeros((0, 3))), dtype=float).reshape(-1, 3)
        normal = h.get("skinNormal")
        skin = Skin(points, name=coord.def_name,
                    normals=None if normal is None else np.asarray(normal.get("vector"), dtype=float).reshape(-1, 3))
        for node in shapes:
            for m in self.geometry(node, np.eye(4), "skin"):
                if m.points.shape != points.shape or not np.array_equal(m.points, points):
                    self.warn(node, "a skin shape does not use the humanoid's skinCoord; kept with its own points")
                skin.meshes.append(m)
        return skin

    def joint_roots(self, nodes, owner) -> list[vrml.Node]:
        out = []
        for n in nodes:
            r = role(n)
            if r == "Joint":
                out.append(n)
            elif r is None and n.type in ("Group", "Transform"):
                if n.type == "Transform" and not np.array_equal(_node_matrix(n), np.eye(4)):
                    self.warn(n, "Transform around the skeleton root is not supported; ignored")
                out.extend(self.joint_roots(n.get("children") or [], owner))
            else:
                self.warn(n, f"{n.type} in the humanoid's body is not a Joint; ignored")
        return out

    def joint_tree(self, node: vrml.Node, parent: Joint | None) -> Joint | None:
        """The joint and its subtree, as authored; each segment's geometry in its joint's frame."""
        if id(node) in self.seen_joints:
            self.warn(node, f"joint {node.get('name')!r} is USEd twice in the skeleton; "
                      "the second use is ignored")
            return None
        self.seen_joints.add(id(node))
        name = node.get("name") or node.def_name
        if not name:
            raise HumanoidError(f"{self.scene.filename}:{node.line}: Joint without a name")
        if isinstance(name, str) and name.startswith("hanim_") and not node.get("name"):
            name = name[6:]
        j = Joint(
            name=str(name),
            center=_vec3(node.get("center")),
            translation=_vec3(node.get("translation")),
            rotation=_rot(node.get("rotation")),
            scale=tuple(_vec3(node.get("scale"), (1, 1, 1))),
            scale_orientation=_rot(node.get("scaleOrientation")),
            llimit=_floats(node.get("llimit")),
            ulimit=_floats(node.get("ulimit")),
            limit_orientation=_rot(node.get("limitOrientation")),
            stiffness=_floats(node.get("stiffness")),
            parent=parent,
            # A center of 0 0 0 is what 1.1 files such as AndyLow leave unset.
            has_center=bool(np.any(_vec3(node.get("center")) != 0.0)),
        )
        if node.get("skinCoordIndex") is not None:
            j.skin_index = np.asarray(node.get("skinCoordIndex"), dtype=np.int64).reshape(-1)
            weights = node.get("skinCoordWeight")
            j.skin_weight = (np.ones(len(j.skin_index)) if weights is None
                             else np.asarray(weights, dtype=float).reshape(-1))
            if len(j.skin_weight) not in (len(j.skin_index), 1):
                raise HumanoidError(f"{self.scene.filename}:{node.line}: joint {j.name} has "
                                    f"{len(j.skin_index)} skinCoordIndex values but {len(j.skin_weight)} weights")
            if len(j.skin_weight) == 1:
                j.skin_weight = np.full(len(j.skin_index), float(j.skin_weight[0]))
        # The model keeps the joint as authored and its geometry in the joint's own
        # frame; baked() turns that into the humanoid frame when the rebase needs it.
        own = np.eye(4)
        loose: list[Mesh] = []
        for child in node.get("children") or []:
            r = role(child)
            if r == "Joint":
                sub = self.joint_tree(child, j)
                if sub is not None:
                    j.children.append(sub)
            elif r == "Segment":
                seg = self.segment(child, j)
                if j.segment is None:
                    j.segment = seg
                else:
                    self.warn(child, f"joint {j.name} has more than one segment; "
                              f"segment {seg.name} is merged into {j.segment.name}")
                    j.segment.meshes.extend(seg.meshes)
                    j.segment.sites.extend(seg.sites)
            elif r == "Site":
                if j.segment is None:
                    j.segment = Segment(f"{j.name}_segment")
                j.segment.sites.append(self.site(child, own))
            else:
                loose.extend(self.geometry(child, own, j.name))
        if loose:
            self.warn(node, f"joint {j.name} holds geometry outside a segment; it is kept in its segment")
            if j.segment is None:
                j.segment = Segment(f"{j.name}_segment")
            j.segment.meshes.extend(loose)
        return j

    def segment(self, node: vrml.Node, joint: Joint) -> Segment:
        """A segment, in its joint's frame."""
        own = np.eye(4)
        name = node.get("name") or node.def_name or f"{joint.name}_segment"
        seg = Segment(str(name), mass=float(node.get("mass") or 0.0), center_of_mass=_vec3(node.get("centerOfMass")))
        coord = node.get("coord")
        if isinstance(coord, vrml.Node):
            seg.coord = np.asarray(coord.get("point", np.zeros((0, 3))), dtype=float).reshape(-1, 3)
            seg.coord_name = coord.def_name
        seg.displacers = [d for d in (node.get("displacers") or []) if role(d) == "Displacer"]
        if seg.displacers and seg.coord is None:
            self.warn(node, f"segment {name} has displacers but no coord for them to move")
        for child in node.get("children") or []:
            r = role(child)
            if r == "Joint":
                # Some 1.1 files nest the child joints inside the segment.
                sub = self.joint_tree(child, joint)
                if sub is not None:
                    joint.children.append(sub)
            elif r == "Site":
                seg.sites.append(self.site(child, own))
            else:
                seg.meshes.extend(self.geometry(child, own, str(name)))
        if isinstance(coord, vrml.Node):
            for m in seg.meshes:  # shapes drawing the segment's own coord, which the displacers move
                m.shares_coord = m.coord_id == id(coord) and np.array_equal(m.points, seg.coord)
        return seg

    def site(self, node: vrml.Node, world: np.ndarray) -> Site:
        name = node.get("name") or node.def_name or "site"
        plain = node.get("center") is None and node.get("scale") is None and node.get("scaleOrientation") is None
        if plain and np.array_equal(world, np.eye(4)):
            # Kept exactly as authored (a round trip must not pass it through a matrix).
            return Site(str(name), translation=_vec3(node.get("translation")), rotation=_rot(node.get("rotation")),
                        children=list(node.get("children") or []), def_name=node.def_name)
        M = world @ _node_matrix(node)
        R = M[:3, :3]
        rot = _matrix_to_rotation(R / np.cbrt(max(abs(np.linalg.det(R)), 1e-300)))
        return Site(str(name), translation=M[:3, 3].copy(), rotation=rot,
                    children=list(node.get("children") or []), def_name=node.def_name)

    def view_site(self, node: vrml.Node, index: int) -> Site:
        if role(node) == "Site":
            return self.site(node, np.eye(4))
        label = node.def_name or f"viewpoint{index}"
        return Site(f"{label}_view", children=[node])

    def geometry(self, node: vrml.Node, M: np.ndarray, owner: str) -> list[Mesh]:
        """Meshes of a Shape, Group or Transform, baked into the owner's frame."""
        t = node.type
        if t in ("Group", "Transform", "Billboard", "Collision", "Anchor"):
            if t == "Transform":
                M = M @ _node_matrix(node)
            out: list[Mesh] = []
            for c in node.get("children") or []:
                out.extend(self.geometry(c, M, owner))
            return out
        if t == "Switch":
            choice = node.get("choice") or []
            which = int(node.get("whichChoice", -1))
            return self.geometry(choice[which], M, owner) if 0 <= which < len(choice) else []
        if t == "LOD":
            levels = node.get("level") or []
            return self.geometry(levels[0], M, owner) if levels else []
        if t == "Shape":
            mesh = self.shape(node, M, owner)
            return [] if mesh is None else [mesh]
        if t in ("WorldInfo",):
            return []
        self.warn(node, f"{t} in segment {owner} is not geometry and is not carried over")
        return []

    def shape(self, node: vrml.Node, M: np.ndarray, owner: str) -> Mesh | None:
        geom = node.get("geometry")
        app = node.get("appearance")
        appearance = self.appearance(app) if isinstance(app, vrml.Node) else None
        if geom is None:
            return None
        kind = geom.type
        if kind in ("Box", "Sphere", "Cylinder", "Cone"):
            points, index = _primitive(geom)
            fields: dict[str, Any] = {"solid": bool(geom.get("solid", True))}
            kind = "IndexedFaceSet"
            self.warn(geom, f"{geom.type} in segment {owner} is tessellated into an IndexedFaceSet")
        elif kind in ("IndexedFaceSet", "IndexedLineSet", "PointSet"):
            coord = geom.get("coord")
            if coord is None:
                return None
            points = np.asarray(coord.get("point", np.zeros((0, 3))), dtype=float).reshape(-1, 3)
            index = np.asarray(geom.get("coordIndex", np.zeros(0, dtype=np.int64)), dtype=np.int64).reshape(-1)
            if index.size and (index.max() >= len(points) or index.min() < -1):
                raise HumanoidError(
                    f"{self.scene.filename}:{geom.line}: coordIndex of {kind} in segment {owner} "
                    f"refers to vertex {int(index.max())} but Coordinate has {len(points)} points")
            fields = {k: v for k, v in geom.fields.items()
                      if k not in ("coord", "coordIndex", "normal", "texCoord", "color")}
        else:
            raise HumanoidError(
                f"{self.scene.filename}:{geom.line}: {kind} geometry in segment {owner} "
                "is not supported (use IndexedFaceSet, IndexedLineSet, PointSet or a primitive)")
        pts = _apply(M, points)
        normals = tex = colors = None
        if geom.type == kind:
            nnode = geom.get("normal")
            if isinstance(nnode, vrml.Node):
                normals = np.asarray(nnode.get("vector", np.zeros((0, 3))), dtype=float).reshape(-1, 3)
                if not np.array_equal(M, np.eye(4)):
                    normals = normals @ np.linalg.inv(M[:3, :3])
                    lengths = np.linalg.norm(normals, axis=1, keepdims=True)
                    normals = normals / np.where(lengths == 0, 1, lengths)
            tnode = geom.get("texCoord")
            if isinstance(tnode, vrml.Node):
                tex = np.asarray(tnode.get("point", np.zeros((0, 2))), dtype=float).reshape(-1, 2)
            cnode = geom.get("color")
            if isinstance(cnode, vrml.Node):
                colors = np.asarray(cnode.get("color", np.zeros((0, 3))), dtype=float).reshape(-1, 3)
        coord = geom.get("coord")
        return Mesh(kind, pts, index, fields, normals, tex, colors, appearance,
                    name=geom.def_name, key=(id(geom), M.tobytes()),
                    coord_id=id(coord) if isinstance(coord, vrml.Node) and np.array_equal(M, np.eye(4)) else None)

    def appearance(self, node: vrml.Node) -> Appearance:
        cache = self.__dict__.setdefault("_appearances", {})
        if id(node) not in cache:
            cache[id(node)] = Appearance(node)
        return cache[id(node)]


def _matrix_to_rotation(R: np.ndarray) -> tuple:
    """SFRotation (unit axis, angle in [0, pi]) of a 3x3 rotation matrix."""
    angle = float(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))
    if angle < 1e-12:
        return IDENTITY_ROTATION
    axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    n = np.linalg.norm(axis)
    if n < 1e-9:  # angle near pi: axis from the symmetric part
        d = np.diag(R)
        i = int(np.argmax(d))
        axis = (R[:, i] + np.eye(3)[i]) / 2.0
        n = np.linalg.norm(axis)
    axis = axis / n
    return (float(axis[0]), float(axis[1]), float(axis[2]), angle)


def _primitive(geom: vrml.Node) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    if geom.type == "Box":
        m = trimesh.creation.box(extents=geom.get("size", (2, 2, 2)))
    elif geom.type == "Sphere":
        m = trimesh.creation.uv_sphere(radius=float(geom.get("radius", 1.0)), count=(12, 12))
    elif geom.type == "Cylinder":
        m = trimesh.creation.cylinder(radius=float(geom.get("radius", 1.0)),
                                      height=float(geom.get("height", 2.0)), sections=16)
        m.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0]))
    else:
        m = trimesh.creation.cone(radius=float(geom.get("bottomRadius", 1.0)),
                                  height=float(geom.get("height", 2.0)), sections=16)
        # trimesh's cone stands on z=0 along +z; VRML's is centred on the origin along +y.
        m.apply_translation([0, 0, -float(geom.get("height", 2.0)) / 2])
        m.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0]))
    faces = np.asarray(m.faces, dtype=np.int64)
    index = np.hstack([faces, -np.ones((len(faces), 1), dtype=np.int64)]).reshape(-1)
    return np.asarray(m.vertices, dtype=float), index


def from_scene(scene: vrml.Scene) -> Humanoid:
    """The first H-Anim humanoid of a parsed VRML97 scene, in the humanoid frame.

    Raises :class:`~hanim_tools.errors.HumanoidError` when the scene holds no
    humanoid or its skeleton cannot be used.
    """
    return _Extractor(scene).humanoid()


def baked(h: Humanoid) -> Humanoid:
    """The same humanoid in the humanoid frame, at the pose it was authored in.

    Every joint's transform is applied to its segment's vertices, normals and
    sites; each joint keeps only its center, now in the humanoid frame
    (translations zero, rotations identity). A joint authored with a rotation
    or scale is taken as posed, with a warning.
    """
    mats = h.world_matrices()
    warnings = list(h.warnings)
    new: dict[int, Joint] = {}
    for j in h.root.walk():
        M = mats[j.name]
        if abs(j.rotation[3]) > 1e-12 or not np.allclose(j.scale, 1.0):
            warnings.append(f"{h.source}: joint {j.name} is not at its default pose (rotation or scale "
                            "set); its geometry is taken as posed")
            log.warning(warnings[-1])
        seg = None
        if j.segment is not None:
            s = j.segment
            R = M[:3, :3]
            meshes = []
            for m in s.meshes:
                if np.array_equal(M, np.eye(4)):
                    meshes.append(m)
                    continue
                normals = m.normals
                if normals is not None:
                    normals = normals @ np.linalg.inv(R)
                    normals = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-300)
                meshes.append(m.replaced(_apply(M, m.points), normals, M.tobytes()))
            sites = []
            for t in s.sites:
                SM = M @ transform_matrix(t.translation, t.rotation)
                sites.append(Site(t.name, SM[:3, 3].copy(), _matrix_to_rotation(SM[:3, :3]), t.children, t.def_name))
            if s.displacers and not np.allclose(M[:3, :3], np.eye(3)):
                warnings.append(f"{h.source}: segment {s.name}: its displacements are not turned with "
                                "the joint's authored rotation")
            seg = s.moved(M, meshes, sites)
        new[id(j)] = Joint(
            name=j.name, center=(M @ np.append(j.center, 1.0))[:3], llimit=j.llimit, ulimit=j.ulimit,
            limit_orientation=j.limit_orientation, stiffness=j.stiffness, segment=seg,
            has_center=j.has_center, skin_index=j.skin_index, skin_weight=j.skin_weight,
        )
    for j in h.root.walk():
        for c in j.children:
            new[id(c)].parent = new[id(j)]
            new[id(j)].children.append(new[id(c)])
    out = Humanoid(
        name=h.name, root=new[id(h.root)], version=h.version, info=list(h.info), translation=h.translation,
        rotation=h.rotation, scale=h.scale, scale_orientation=h.scale_orientation, center=h.center,
        view_sites=list(h.view_sites), source=h.source, warnings=warnings, order=h.order,
        skin=h.skin,
    )
    return out
