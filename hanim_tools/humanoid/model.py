"""The H-Anim model (ISO/IEC 19774-1 concepts): a tree of joints with segments, meshes and sites.

The model is a tree of :class:`Joint` objects, each with at most one
:class:`Segment` holding :class:`Mesh` geometry and :class:`Site` objects.
Vertex arrays are ``(N, 3)`` float64 in metres. A :class:`Humanoid` as the
readers return it (:mod:`.extract`) is *as authored*: each joint's center,
translation and rotation as the file set them, each segment's geometry in its
joint's frame. :func:`baked` turns that into the **humanoid frame** (the
frame of the Humanoid node's children) with every joint transform applied to
the vertices, which is where the rebase step measures. For H-Anim 1.1 files
such as AndyLow and Nancy, whose joints set only centers, the two are the
same.

Non-geometry content (appearances, site children, displacers) is kept as
:class:`~hanim_tools.scene.Node` objects of the scene graph.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field
from typing import Any, Iterator

import numpy as np

from hanim_tools import scene
from hanim_tools.quat import IDENTITY_SFROTATION, sfrotation_from_matrix, sfrotation_matrix

__all__ = [
    "baked",
    "Appearance",
    "Mesh",
    "Site",
    "Segment",
    "Kept",
    "Skin",
    "Joint",
    "Humanoid",
    "transform_matrix",
    "transform_from_matrix",
    "IDENTITY_ROTATION",
    "SCRIPT_NAME",
]

log = logging.getLogger(__name__)

IDENTITY_ROTATION = IDENTITY_SFROTATION
SCRIPT_NAME = "MotionUpdater"  # the Script of hanim-rebase's output whose set_pose drives the joints


def transform_matrix(translation=(0, 0, 0), rotation=IDENTITY_ROTATION, scale=(1, 1, 1),
                     scale_orientation=IDENTITY_ROTATION, center=(0, 0, 0)) -> np.ndarray:
    """4x4 matrix of an X3D/VRML Transform: T * C * R * SR * S * -SR * -C.

    ISO/IEC 14772-1 6.52 (Transform); the same composition serves HAnimJoint,
    HAnimSite and HAnimHumanoid.
    """
    M = np.eye(4)
    R = sfrotation_matrix(rotation)
    SR = sfrotation_matrix(scale_orientation)
    L = R @ SR @ np.diag(np.asarray(scale, dtype=float)) @ SR.T
    c = np.asarray(center, dtype=float)
    M[:3, :3] = L
    M[:3, 3] = np.asarray(translation, dtype=float) + c - L @ c
    return M


def transform_from_matrix(M: np.ndarray) -> tuple[np.ndarray, tuple, tuple, tuple]:
    """(translation, rotation, scale, scaleOrientation) of an X3D Transform (center zero) equal to ``M``.

    The inverse of :func:`transform_matrix`, for any affine 4x4: with the
    singular value decomposition ``L = U S V^T``, rotation ``U V^T``,
    scaleOrientation ``V`` and scale ``S`` give ``R SR S SR^-1 = L`` (a mirror
    goes into one negative scale). A matrix without rotation or scale gives
    identity rotations and unit scale exactly.
    """
    L = M[:3, :3]
    t = M[:3, 3].copy()
    if np.allclose(L, np.eye(3), rtol=0, atol=1e-12):
        return t, IDENTITY_SFROTATION, (1.0, 1.0, 1.0), IDENTITY_SFROTATION
    U, S, Vt = np.linalg.svd(L)
    V = Vt.T
    if np.linalg.det(U) < 0:
        U[:, 2] = -U[:, 2]
        S = S.copy()
        S[2] = -S[2]
    if np.linalg.det(V) < 0:
        V[:, 2] = -V[:, 2]
        S[2] = -S[2]
    if np.allclose(S, S[0], rtol=1e-12, atol=0):  # uniform: no scaleOrientation (it would be arbitrary)
        return t, sfrotation_from_matrix(U @ V.T), (float(S[0]),) * 3, IDENTITY_SFROTATION
    return (t, sfrotation_from_matrix(U @ V.T), tuple(float(v) for v in S), sfrotation_from_matrix(V))


def _apply(M: np.ndarray, points: np.ndarray) -> np.ndarray:
    if np.array_equal(M, np.eye(4)):
        return points
    return points @ M[:3, :3].T + M[:3, 3]


@dataclass(eq=False)
class Appearance:
    """An Appearance node kept as a generic node; shared by object identity."""

    node: scene.Node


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
        return dataclasses.replace(self, points=points, normals=normals, fields=dict(self.fields), key=key)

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
    children: list[scene.Node] = field(default_factory=list)
    def_name: str | None = None
    extras: dict[str, Any] = field(default_factory=dict)  # source fields the model does not interpret


@dataclass(eq=False)
class Kept:
    """Shared content of a segment kept as the scene has it (a DEF/USE subtree too large to expand).

    ``node`` is the scene subtree, written back as it is (its sharing intact);
    ``matrix`` (4, 4) places it in the segment's frame; ``points`` (N, 3) are the
    distinct vertex positions of its geometry in that frame (each shared
    placement once), which is all the rebase needs to measure it; ``shapes``
    counts the shape instances it stands for.
    """

    node: scene.Node
    matrix: np.ndarray
    points: np.ndarray
    shapes: int

    def moved(self, M: np.ndarray) -> Kept:
        return Kept(self.node, M @ self.matrix, _apply(M, self.points), self.shapes)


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
    displacers: list[scene.Node] = field(default_factory=list)
    kept: list[Kept] = field(default_factory=list)
    source_def: str | None = None  # the segment's DEF name in the source (ROUTEs may name it)
    extras: dict[str, Any] = field(default_factory=dict)  # source fields the model does not interpret

    def moved(self, M: np.ndarray, meshes: list[Mesh], sites: list[Site]) -> Segment:
        """A copy with new meshes and sites, its coord points, center of mass and kept content moved by
        the 4x4 ``M``."""
        coord = None if self.coord is None else _apply(M, self.coord)
        return dataclasses.replace(self, meshes=meshes, sites=sites, coord=coord,
                                   center_of_mass=_apply(M, self.center_of_mass[None])[0],
                                   kept=[k.moved(M) for k in self.kept])

    @property
    def points(self) -> np.ndarray:
        """All the segment's points (its meshes', and its kept content's distinct ones), (N, 3)."""
        arrays = [m.points for m in self.meshes] + [k.points for k in self.kept]
        return np.concatenate(arrays) if arrays else np.zeros((0, 3))

    @property
    def vertex_count(self) -> int:
        return sum(len(m.points) for m in self.meshes) + sum(len(k.points) for k in self.kept)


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
    source_def: str | None = None  # the joint's DEF name in the source (ROUTEs name it)
    # A skinned humanoid's HAnimDisplacers on the joint (morphs of the skin; the scene nodes as read).
    displacers: list[scene.Node] = field(default_factory=list)
    extras: dict[str, Any] = field(default_factory=dict)  # source fields the model does not interpret (metadata...)
    # What an animated translation must add to the source's values to place the joint the same
    # (the rebase moves the joint's position into its translation).
    translation_offset: np.ndarray = field(default_factory=lambda: np.zeros(3))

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
    motion_updater: bool = False  # the source has hanim-rebase's MotionUpdater Script and its ROUTEs
    source_format: str = ""  # the reader that made it: 'x3d' or 'vrml'
    scene_before: list[scene.Node] = field(default_factory=list)  # the scene's root nodes before the humanoid
    scene_after: list[scene.Node] = field(default_factory=list)  # and after it (written as they are)
    # The root node that holds the humanoid (a Group, a Transform...), written as it is with the
    # humanoid in place of ``source_node``, the humanoid's own node in the source.
    scene_holder: scene.Node | None = None
    source_node: scene.Node | None = None
    source_def: str | None = None  # the humanoid's DEF name in the source (ROUTEs may name it)
    protos: list[scene.Proto] = field(default_factory=list)  # the scene's PROTOs other than H-Anim's
    extras: dict[str, Any] = field(default_factory=dict)  # source fields the model does not interpret (metadata...)
    routes: list[scene.Route] = field(default_factory=list)  # the scene's ROUTEs, by source DEF names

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
                sites.append(dataclasses.replace(t, translation=SM[:3, 3].copy(),
                                                 rotation=sfrotation_from_matrix(SM[:3, :3])))
            if s.displacers and not np.allclose(M[:3, :3], np.eye(3)):
                warnings.append(f"{h.source}: segment {s.name}: its displacements are not turned with "
                                "the joint's authored rotation")
            seg = s.moved(M, meshes, sites)
        new[id(j)] = Joint(
            name=j.name, center=(M @ np.append(j.center, 1.0))[:3], llimit=j.llimit, ulimit=j.ulimit,
            limit_orientation=j.limit_orientation, stiffness=j.stiffness, segment=seg,
            # A joint the file placed by its translation is placed as surely as by its center.
            has_center=j.has_center or bool(np.any(j.translation != 0)),
            skin_index=j.skin_index, skin_weight=j.skin_weight, source_def=j.source_def,
            displacers=list(j.displacers), extras=dict(j.extras),
            translation_offset=j.translation_offset - j.translation,  # baking folds the translation in
        )
    for j in h.root.walk():
        for c in j.children:
            new[id(c)].parent = new[id(j)]
            new[id(j)].children.append(new[id(c)])
    return dataclasses.replace(h, root=new[id(h.root)], info=list(h.info), view_sites=list(h.view_sites),
                               warnings=warnings)
