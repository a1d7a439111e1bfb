"""Extraction of the H-Anim humanoid from a scene graph (either reader's).

:func:`from_scene` finds the humanoid in a parsed scene — H-Anim 1.1 PROTO
instances (``Humanoid``/``Joint``/``Segment``/``Site``, also with an
``HAnim`` prefix) or X3D ``HAnim*`` nodes — walks ``humanoidBody`` (1.1) or
``skeleton`` (2.0), and returns a :class:`~hanim_tools.humanoid.model.Humanoid`
*as authored*: each joint's center, translation and rotation as the file set
them, and each segment's geometry in its joint's frame (Transforms inside a
segment are applied to the vertices). The model's :func:`~hanim_tools.humanoid.model.baked`
turns that into the humanoid frame.
"""

from __future__ import annotations

import logging

import numpy as np

from hanim_tools import scene
from hanim_tools.errors import HumanoidError
from hanim_tools.humanoid.content import KEEP_SHAPES, KEEP_TOTAL, MAX_SHAPES, SegmentContent, node_matrix, role
from hanim_tools.humanoid.model import (
    IDENTITY_ROTATION,
    Humanoid,
    Joint,
    Kept,
    Mesh,
    Segment,
    Site,
    Skin,
)
from hanim_tools.quat import sfrotation_from_matrix

__all__ = ["from_scene", "role", "MAX_SHAPES", "KEEP_SHAPES", "KEEP_TOTAL"]

# The fields of each H-Anim node that the model interprets; any other field the source sets is kept in
# the node's ``extras`` and written back as it is (metadata, description, loa...). Bounding boxes of
# joints, segments and sites are left out: the rebase moves what they bound and browsers compute them.
_MODELED = {
    "Humanoid": {"name", "version", "info", "translation", "rotation", "scale", "scaleOrientation", "center",
                 "skeleton", "humanoidBody", "joints", "segments", "sites", "viewpoints", "skin", "skinCoord",
                 "skinNormal"},
    "Joint": {"name", "center", "translation", "rotation", "scale", "scaleOrientation", "llimit", "ulimit",
              "limitOrientation", "stiffness", "children", "skinCoordIndex", "skinCoordWeight", "displacers",
              "bboxCenter", "bboxSize"},
    "Segment": {"name", "mass", "centerOfMass", "children", "coord", "displacers", "bboxCenter", "bboxSize"},
    "Site": {"name", "translation", "rotation", "children", "center", "scale", "scaleOrientation", "bboxCenter",
             "bboxSize"},
}

log = logging.getLogger(__name__)

# --------------------------------------------------------------------------
# Extraction from a VRML97 scene.

def _vec3(value, default=(0.0, 0.0, 0.0)) -> np.ndarray:
    if value is None or isinstance(value, scene.IsLink):
        value = default
    arr = np.asarray(value, dtype=float).reshape(-1)
    if arr.size != 3:
        raise HumanoidError(f"expected 3 numbers, got {arr.size}")
    return arr


def _rot(value) -> tuple:
    if value is None or isinstance(value, scene.IsLink):
        return IDENTITY_ROTATION
    return tuple(float(v) for v in np.asarray(value, dtype=float).reshape(-1)[:4])


def _floats(value) -> list[float]:
    if value is None:
        return []
    return [float(v) for v in np.asarray(value, dtype=float).reshape(-1)]


_node_matrix = node_matrix


class _Extractor:
    def __init__(self, scene: scene.Scene) -> None:
        self.scene = scene
        self.warnings: list[str] = []
        self.seen_joints: set[int] = set()
        self.joint_lines: dict[str, int] = {}  # joint name -> the line it was first defined on
        self.content = SegmentContent(scene, self.site)
        self.weight_mismatches: list[tuple[str, int, int, int]] = []  # joint, line, indices, weights
        self.segment_lines: dict[str, int] = {}  # segment name -> the line it was first defined on
        self.renamed: dict[str, list[str]] = {}  # "joint"/"segment" -> what was said of each renaming
        self.not_x3d: dict[str, list[int]] = {}  # "HAnimJoint.field" -> source lines: fields X3D does not have

    def unique_name(self, kind: str, name: str, node: scene.Node, lines: dict[str, int]) -> str:
        """``name``, or when an earlier joint (segment) has it, the first free ``name_2``, ``name_3``...

        Browsers take a file that names two joints alike (FreeWRL's marvin does); H-Anim names must
        be unique, so the later one is renamed and the user told (one warning per kind, at the end).
        """
        if name not in lines:
            return name
        k = 2
        while f"{name}_{k}" in lines:
            k += 1
        self.renamed.setdefault(kind, []).append(
            f"{self.scene.filename}:{node.line}: a second {kind} named {name!r} (the first is at line "
            f"{lines[name]}) is renamed {name + '_' + str(k)!r}")
        return f"{name}_{k}"

    def extras(self, node: scene.Node, r: str) -> dict:
        """The fields of an H-Anim node the model does not interpret, kept where X3D's HAnim node has
        them; the others are counted for one warning per field."""
        out = {}
        for k, v in node.fields.items():
            if k in _MODELED[r] or v is None or isinstance(v, scene.IsLink):
                continue
            if scene.field_type("HAnim" + r, k) is None and k != "metadata":
                self.not_x3d.setdefault(f"HAnim{r}.{k}", []).append(node.line)
                continue
            out[k] = v
        return out

    def warn(self, node: scene.Node | None, message: str) -> None:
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
        before, holder, after = self.scene_around(h)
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
        order = [j.get("name") for j in (h.get("joints") or []) if isinstance(j, scene.Node)]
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
        human.scene_before, human.scene_after = before, after
        human.scene_holder, human.source_node, human.source_def = holder, h, h.def_name
        human.protos = [p for p in self.scene.protos.values() if p.name not in scene.HANIM_PROTOS]
        human.extras = self.extras(h, "Humanoid")
        for what, lines in self.not_x3d.items():
            self.warnings.append(f"{self.scene.filename}:{lines[0]}: {len(lines)} {what} field(s) not carried over: "
                                 "X3D's H-Anim node has no such field")
            log.warning(self.warnings[-1])
        human.routes = list(self.scene.routes)
        for kind, said in self.renamed.items():
            more = f" (and {len(said) - 1} more {kind}s named alike)" if len(said) > 1 else ""
            self.warnings.append(f"{said[0]}{more}; {kind} names must be unique")
            log.warning(self.warnings[-1])
        if self.weight_mismatches:
            name, line, ni, nw = self.weight_mismatches[0]
            self.warnings.append(
                f"{self.scene.filename}:{line}: {len(self.weight_mismatches)} joint(s) have skinCoordIndex and "
                f"skinCoordWeight of different lengths (first {name}: {ni} indices, {nw} weights); "
                "their common length is used, as browsers do")
            log.warning(self.warnings[-1])
        listed = {j.name for j in human.root.walk()}
        missing = [n for n in (human.order or []) if n not in listed]
        if missing:
            self.warn(h, f"joints list names joints not in the skeleton: {', '.join(missing)}")
        human.warnings = self.warnings
        return human

    def scene_around(self, h: scene.Node) -> tuple[list[scene.Node], scene.Node | None, list[scene.Node]]:
        """The scene's root nodes before the humanoid, the root that holds it (None when the humanoid
        is a root itself) and those after it, all carried as they are."""
        before: list[scene.Node] = []
        after: list[scene.Node] = []
        holder = None
        seen_humanoid = False
        for n in self.scene.nodes:
            if not seen_humanoid and (n is h or self._holds(n, h)):
                seen_humanoid = True
                holder = None if n is h else n
                continue
            (after if seen_humanoid else before).append(n)
        return before, holder, after

    def _holds(self, node: scene.Node, target: scene.Node) -> bool:
        return any(n is target for n in scene.walk_nodes([node]))

    def skin(self, h: scene.Node) -> Skin | None:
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
            self.content.kept = []
            for m in self.content.geometry(node, np.eye(4), "skin"):
                if m.points.shape != points.shape or not np.array_equal(m.points, points):
                    self.warn(node, "a skin shape does not use the humanoid's skinCoord; kept with its own points")
                skin.meshes.append(m)
            if self.content.kept:
                raise HumanoidError(f"{self.scene.filename}:{node.line}: the skin holds a {self.content.kept[0].node.type} "
                                    "that is not a shape of point geometry; a skin must be made of those")
        return skin

    def joint_roots(self, nodes, owner) -> list[scene.Node]:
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

    def joint_tree(self, node: scene.Node, parent: Joint | None) -> Joint | None:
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
        name = self.unique_name("joint", str(name), node, self.joint_lines)
        self.joint_lines[str(name)] = node.line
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
            source_def=node.def_name,
            # A center of 0 0 0 is what 1.1 files such as AndyLow leave unset.
            has_center=bool(np.any(_vec3(node.get("center")) != 0.0)),
        )
        if node.get("skinCoordIndex") is not None:
            self.skin_of(j, node)
        j.displacers = [d for d in (node.get("displacers") or []) if role(d) == "Displacer"]
        j.extras = self.extras(node, "Joint")
        # The model keeps the joint as authored and its geometry in the joint's own
        # frame; baked() turns that into the humanoid frame when the rebase needs it.
        own = np.eye(4)
        loose: list[Mesh] = []
        loose_kept: list[Kept] = []
        loose_sites: list[Site] = []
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
                    j.segment.kept.extend(seg.kept)
            elif r == "Site":
                if j.segment is None:
                    j.segment = Segment(f"{j.name}_segment")
                j.segment.sites.append(self.site(child, own))
            else:
                self.content.into(loose_kept, loose_sites, False)
                loose.extend(self.content.geometry(child, own, j.name))
        if loose or loose_kept or loose_sites:
            if loose or loose_kept:
                self.warn(node, f"joint {j.name} holds geometry outside a segment; it is kept in its segment")
            if j.segment is None:
                j.segment = Segment(f"{j.name}_segment")
            j.segment.meshes.extend(loose)
            j.segment.kept.extend(loose_kept)
            j.segment.sites.extend(loose_sites)
        return j

    def skin_of(self, j: Joint, node: scene.Node) -> None:
        """The joint's skinCoordIndex and skinCoordWeight; one weight stands for every vertex."""
        j.skin_index = np.asarray(node.get("skinCoordIndex"), dtype=np.int64).reshape(-1)
        weights = node.get("skinCoordWeight")
        j.skin_weight = (np.ones(len(j.skin_index)) if weights is None
                         else np.asarray(weights, dtype=float).reshape(-1))
        if len(j.skin_weight) not in (len(j.skin_index), 1):
            # Real exporters write this and browsers take the common length: so do we, and say so.
            self.weight_mismatches.append((j.name, node.line, len(j.skin_index), len(j.skin_weight)))
            n = min(len(j.skin_index), len(j.skin_weight))
            j.skin_index, j.skin_weight = j.skin_index[:n], j.skin_weight[:n]
        if len(j.skin_weight) == 1:
            j.skin_weight = np.full(len(j.skin_index), float(j.skin_weight[0]))

    def segment(self, node: scene.Node, joint: Joint) -> Segment:
        """A segment, in its joint's frame."""
        own = np.eye(4)
        name = node.get("name") or node.def_name or f"{joint.name}_segment"
        name = self.unique_name("segment", str(name), node, self.segment_lines)
        self.segment_lines[name] = node.line
        seg = Segment(str(name), mass=float(node.get("mass") or 0.0), center_of_mass=_vec3(node.get("centerOfMass")),
                      source_def=node.def_name, extras=self.extras(node, "Segment"))
        coord = node.get("coord")
        if isinstance(coord, scene.Node):
            seg.coord = np.asarray(coord.get("point", np.zeros((0, 3))), dtype=float).reshape(-1, 3)
            seg.coord_name = coord.def_name
        seg.displacers = [d for d in (node.get("displacers") or []) if role(d) == "Displacer"]
        if seg.displacers and seg.coord is None:
            self.warn(node, f"segment {name} has displacers but no coord for them to move")
        keep = sum(self.content.instances(c) for c in node.get("children") or []
                   if isinstance(c, scene.Node) and role(c) is None) > KEEP_TOTAL
        self.content.into(seg.kept, seg.sites, keep)
        for child in node.get("children") or []:
            r = role(child)
            if r == "Joint":
                # Some 1.1 files nest the child joints inside the segment.
                sub = self.joint_tree(child, joint)
                if sub is not None:
                    joint.children.append(sub)
                self.content.into(seg.kept, seg.sites, keep)
            elif r == "Site":
                seg.sites.append(self.site(child, own))
            else:
                seg.meshes.extend(self.content.geometry(child, own, str(name)))
        if isinstance(coord, scene.Node):
            for m in seg.meshes:  # shapes drawing the segment's own coord, which the displacers move
                m.shares_coord = m.coord_id == id(coord) and np.array_equal(m.points, seg.coord)
        return seg

    def site(self, node: scene.Node, world: np.ndarray) -> Site:
        name = node.get("name") or node.def_name or "site"
        plain = node.get("center") is None and node.get("scale") is None and node.get("scaleOrientation") is None
        if plain and np.array_equal(world, np.eye(4)):
            # Kept exactly as authored (a round trip must not pass it through a matrix).
            return Site(str(name), translation=_vec3(node.get("translation")), rotation=_rot(node.get("rotation")),
                        children=list(node.get("children") or []), def_name=node.def_name,
                        extras=self.extras(node, "Site"))
        M = world @ _node_matrix(node)
        R = M[:3, :3]
        rot = sfrotation_from_matrix(R / np.cbrt(max(abs(np.linalg.det(R)), 1e-300)))
        return Site(str(name), translation=M[:3, 3].copy(), rotation=rot,
                    children=list(node.get("children") or []), def_name=node.def_name,
                    extras=self.extras(node, "Site"))

    def view_site(self, node: scene.Node, index: int) -> Site:
        if role(node) == "Site":
            return self.site(node, np.eye(4))
        label = node.def_name or f"viewpoint{index}"
        return Site(f"{label}_view", children=[node])

def from_scene(scene: scene.Scene) -> Humanoid:
    """The first H-Anim humanoid of a parsed VRML97 scene, in the humanoid frame.

    Raises :class:`~hanim_tools.errors.HumanoidError` when the scene holds no
    humanoid or its skeleton cannot be used.
    """
    return _Extractor(scene).humanoid()


