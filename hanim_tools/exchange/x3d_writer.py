"""X3D XML writer for H-Anim humanoids (ISO/IEC 19775-1 clause 26, 19776-1).

:func:`to_x3d` takes a :class:`~hanim_tools.humanoid.model.Humanoid` and returns
the bytes of an X3D 4.0 (or 3.3) document: an ``HAnimHumanoid`` whose root
joint goes into ``skeleton``, ``HAnimJoint``/``HAnimSegment``/``HAnimSite``
nodes named ``hanim_<name>``, complete ``joints``, ``segments`` and
``sites`` lists (browsers silently ignore joints missing from ``joints``),
and the thesis's Figure 19 mechanism: a ``MotionUpdater`` Script with one
inputOnly MFRotation ``set_pose`` and one outputOnly SFRotation per joint,
each ROUTEd to its joint's ``set_rotation``, so setting ``set_pose`` alone
drives the whole humanoid.

The output is deterministic: no dates, fixed number formatting
(:mod:`hanim_tools.exchange.numfmt`), attributes in a fixed order.
"""

from __future__ import annotations

import logging

import numpy as np
from lxml import etree

from hanim_tools import scene
from hanim_tools.exchange.numfmt import format_float, format_floats, format_ints
from hanim_tools.exchange.x3d_nodes import NCNAME_BAD, NodeWriter, mfstring, value_attr
from hanim_tools.humanoid.model import SCRIPT_NAME, Humanoid, Joint, Kept, Mesh, Site, transform_from_matrix
from hanim_tools.quat import sfrotation_canonical

log = logging.getLogger(__name__)

__all__ = ["to_x3d", "X3DOptions", "SCRIPT_NAME", "pose_order", "joint_def", "rotation_field"]

GENERATOR = "hanim-tools"

_DOCTYPES = {
    "4.0": ("ISO//Web3D//DTD X3D 4.0//EN", "https://www.web3d.org/specifications/x3d-4.0.dtd"),
    "3.3": ("ISO//Web3D//DTD X3D 3.3//EN", "https://www.web3d.org/specifications/x3d-3.3.dtd"),
}

class X3DOptions:
    """Writer options: X3D ``version`` ("4.0" or "3.3"), ``script`` on or off,
    and ``meta``: extra (name, content) pairs for the head."""

    def __init__(self, version: str = "4.0", script: bool = True,
                 meta: list[tuple[str, str]] | None = None, title: str | None = None) -> None:
        if version not in _DOCTYPES:
            raise ValueError(f"X3D version must be 4.0 or 3.3, got {version}")
        self.version = version
        self.script = script
        self.meta = meta or []
        self.title = title


def joint_def(name: str) -> str:
    """The DEF name of a joint, segment or site: ``hanim_<name>``."""
    return "hanim_" + name


def rotation_field(joint: str) -> str:
    """The MotionUpdater output field that is ROUTEd to a joint's set_rotation."""
    return f"{joint}_rotation_changed"


def pose_order(h: Humanoid) -> list[str]:
    """The joint names in ``set_pose`` order: the humanoid's ``joints`` list order."""
    return [j.name for j in h.joints()]


def _rot_attr(rot) -> str | None:
    r = sfrotation_canonical(rot)
    return None if r is None else format_floats(list(r))


def _vec_attr(v, default=(0.0, 0.0, 0.0)) -> str | None:
    arr = np.asarray(v, dtype=float).reshape(-1)
    text = format_floats(arr)
    return None if text == format_floats(np.asarray(default, dtype=float)) else text


def _geometry_attributes(g: etree._Element, m: Mesh) -> None:
    """coordIndex and the geometry's other fields, in a fixed order."""
    if m.kind in ("IndexedFaceSet", "IndexedLineSet"):  # triangle and quad sets keep their own index fields
        g.set("coordIndex", format_ints(m.coord_index))
    for key in sorted(m.fields):
        text = value_attr(m.fields[key])
        if text is not None:
            g.set(key, text)


def _vertex_data(g: etree._Element, m: Mesh) -> None:
    """A mesh's normals, texture coordinates and colours, after its Coordinate."""
    if m.normals is not None:
        etree.SubElement(g, "Normal", vector=format_floats(m.normals, group=3))
    if m.tex_coords is not None:
        etree.SubElement(g, "TextureCoordinate", point=format_floats(m.tex_coords, group=2))
    if m.colors is not None:
        etree.SubElement(g, "Color", color=format_floats(m.colors, group=3))


class _Writer(NodeWriter):
    def __init__(self, h: Humanoid, options: X3DOptions) -> None:
        super().__init__()
        self.h = h
        self.o = options
        self.joint_list: list[Joint] = []
        self.mesh_defs: dict[tuple, str] = {}
        self.mesh_counts: dict[tuple, int] = {}
        self.site_defs: list[str] = []
        self.segment_coord: str | None = None

    # -- document ------------------------------------------------------------
    def document(self) -> bytes:
        v = self.o.version
        xsd = "http://www.w3.org/2001/XMLSchema-instance"
        root = etree.Element("X3D", nsmap={"xsd": xsd})
        root.set("profile", "Immersive")
        root.set("version", v)
        root.set(f"{{{xsd}}}noNamespaceSchemaLocation", f"https://www.web3d.org/specifications/x3d-{v}.xsd")
        head = etree.SubElement(root, "head")
        etree.SubElement(head, "component", name="HAnim" if v == "4.0" else "H-Anim", level="1")
        metas = [("title", self.o.title or f"{self.h.name}.x3d"), ("generator", GENERATOR)]
        if self.h.source:
            metas.append(("source", self.h.source))
        metas.extend(self.o.meta)
        for name, content in metas:
            etree.SubElement(head, "meta", name=name, content=content)
        scene = etree.SubElement(root, "Scene")
        joints = self.h.joints()
        for j in joints:
            self.used_ids.add(joint_def(j.name))
            if j.segment is not None:
                self.used_ids.add(joint_def(j.segment.name))
        self.count_meshes()
        self.joint_list = joints
        self.proto_declarations(scene, self.h.protos)
        for n in self.h.scene_before:
            self.generic(scene, n, "children")
        if self.h.scene_holder is not None:
            self.generic(scene, self.h.scene_holder, "children")  # the humanoid is written in its place
        else:
            self.humanoid(scene, joints)
        for n in self.h.scene_after:
            self.generic(scene, n, "children")
        self.routes(scene, joints)
        if self.o.script:
            self.script(scene, joints)
        pub, sysid = _DOCTYPES[v]
        return etree.tostring(
            root, xml_declaration=True, encoding="UTF-8", pretty_print=True,
            doctype=f'<!DOCTYPE X3D PUBLIC "{pub}" "{sysid}">',
        )

    def count_meshes(self) -> None:
        for j in self.h.root.walk():
            if j.segment is not None:
                for m in j.segment.meshes:
                    if m.key is not None:
                        self.mesh_counts[m.key] = self.mesh_counts.get(m.key, 0) + 1

    def hook(self, parent: etree._Element, node: scene.Node, container: str | None) -> bool:
        """The humanoid's source node, met in the root that holds it, is written as the humanoid."""
        if node is not self.h.source_node:
            return False
        self.humanoid(parent, self.joint_list, container)
        return True

    def humanoid(self, scene: etree._Element, joints: list[Joint], container: str | None = None) -> None:
        h = self.h
        el = etree.SubElement(scene, "HAnimHumanoid")
        el.set("DEF", self.unique_id(h.name))
        if h.source_def:
            self.source_defs.setdefault(h.source_def, el.get("DEF"))
        if container not in (None, "children"):
            el.set("containerField", container)
        el.set("name", NCNAME_BAD.sub("_", h.name))
        el.set("version", "2.0")
        info = list(h.info)
        if self.o.script:
            info.append(f"{SCRIPT_NAME}.set_pose order: " + " ".join(j.name for j in joints))
        if info:
            el.set("info", mfstring(info))
        for attr, value, default in (
            ("translation", h.translation, (0, 0, 0)), ("center", h.center, (0, 0, 0)),
            ("scale", h.scale, (1, 1, 1)),
        ):
            text = _vec_attr(value, default)
            if text is not None:
                el.set(attr, text)
        for attr, rot in (("rotation", h.rotation), ("scaleOrientation", h.scale_orientation)):
            text = _rot_attr(rot)
            if text is not None:
                el.set(attr, text)
        self.extras(el, h.extras)
        self.joint(el, h.root, "skeleton")
        for j in joints:
            etree.SubElement(el, "HAnimJoint", USE=joint_def(j.name), containerField="joints")
        for j in joints:
            if j.segment is not None:
                etree.SubElement(el, "HAnimSegment", USE=joint_def(j.segment.name), containerField="segments")
        for name in self.site_defs:
            etree.SubElement(el, "HAnimSite", USE=name, containerField="sites")
        for site in h.view_sites:
            self.site(el, site, "viewpoints")
        if h.skin is not None:
            self.skin(el, h.skin)

    def extras(self, el: etree._Element, extras: dict) -> None:
        """The source's fields of an H-Anim node that the model does not interpret, as they were."""
        for key, value in extras.items():
            self.write_field(el, key, value)

    def skin(self, parent: etree._Element, skin) -> None:
        """skinCoord (shared by every skin shape), skinNormal and the skin shapes."""
        name = self.unique_id(skin.name or "hanim_skin_coord")
        etree.SubElement(parent, "Coordinate", DEF=name, containerField="skinCoord",
                         point=format_floats(skin.points, group=3))
        if skin.normals is not None:
            etree.SubElement(parent, "Normal", containerField="skinNormal", vector=format_floats(skin.normals, group=3))
        for m in skin.meshes:
            shape = etree.SubElement(parent, "Shape", containerField="skin")
            if m.appearance is not None:
                self.generic(shape, m.appearance.node, "appearance")
            g = etree.SubElement(shape, m.kind)
            _geometry_attributes(g, m)
            etree.SubElement(g, "Coordinate", USE=name)
            _vertex_data(g, m)

    def joint(self, parent: etree._Element, j: Joint, container: str | None) -> None:
        el = etree.SubElement(parent, "HAnimJoint")
        el.set("DEF", joint_def(j.name))
        el.set("name", j.name)
        for attr, value, default in (("center", j.center, (0, 0, 0)), ("translation", j.translation, (0, 0, 0)),
                                     ("scale", j.scale, (1, 1, 1))):
            text = _vec_attr(value, default)
            if text is not None:
                el.set(attr, text)
        for attr, rot in (("rotation", j.rotation), ("scaleOrientation", j.scale_orientation),
                          ("limitOrientation", j.limit_orientation)):
            text = _rot_attr(rot)
            if text is not None:
                el.set(attr, text)
        for attr, values in (("llimit", j.llimit), ("ulimit", j.ulimit), ("stiffness", j.stiffness)):
            if values and not (attr == "stiffness" and not any(values)):
                el.set(attr, format_floats(values))
        if j.skin_index is not None and len(j.skin_index):
            el.set("skinCoordIndex", format_ints(j.skin_index))
            el.set("skinCoordWeight", format_floats(j.skin_weight))
        if container is not None:
            el.set("containerField", container)
        self.extras(el, j.extras)
        for d in j.displacers:
            self.generic(el, d, "displacers")
        if j.segment is not None:
            self.segment(el, j)
        for c in j.children:
            self.joint(el, c, None)

    def segment(self, parent: etree._Element, j: Joint) -> None:
        s = j.segment
        assert s is not None
        el = etree.SubElement(parent, "HAnimSegment")
        el.set("DEF", joint_def(s.name))
        if s.source_def:
            self.source_defs.setdefault(s.source_def, joint_def(s.name))
        el.set("name", s.name)
        if s.mass:
            el.set("mass", format_float(s.mass))
            text = _vec_attr(s.center_of_mass)
            if text is not None:
                el.set("centerOfMass", text)
        self.extras(el, s.extras)
        self.segment_coord = None
        if s.coord is not None:
            # Written first, so that shapes drawing it can USE it.
            c = etree.SubElement(el, "Coordinate", containerField="coord", point=format_floats(s.coord, group=3))
            if s.coord_name or any(m.shares_coord for m in s.meshes):
                self.segment_coord = self.unique_id(s.coord_name or f"{s.name}_coord")
                c.set("DEF", self.segment_coord)
        for k, m in enumerate(s.meshes):
            self.shape(el, m, s.name, k)
        for kept in s.kept:
            self.kept(el, kept)
        for d in s.displacers:
            self.generic(el, d, "displacers")
        for site in s.sites:
            self.site_defs.append(self.site(el, site, None))

    def kept(self, parent: etree._Element, kept: Kept) -> None:
        """Shared content kept as the scene had it, under a Transform that places it (if it moves)."""
        t, rotation, scale, orientation = transform_from_matrix(kept.matrix)
        attrs = {"translation": _vec_attr(t), "rotation": _rot_attr(rotation),
                 "scale": _vec_attr(scale, (1.0, 1.0, 1.0)), "scaleOrientation": _rot_attr(orientation)}
        attrs = {k: v for k, v in attrs.items() if v is not None}
        if attrs:
            parent = etree.SubElement(parent, "Transform", **attrs)
        self.generic(parent, kept.node, "children")

    def site(self, parent: etree._Element, site: Site, container: str | None) -> str:
        el = etree.SubElement(parent, "HAnimSite")
        name = self.unique_id(joint_def(site.name))
        el.set("DEF", name)
        if site.def_name:
            self.source_defs.setdefault(site.def_name, name)
        el.set("name", NCNAME_BAD.sub("_", site.name))
        text = _vec_attr(site.translation)
        if text is not None:
            el.set("translation", text)
        text = _rot_attr(site.rotation)
        if text is not None:
            el.set("rotation", text)
        if container is not None:
            el.set("containerField", container)
        self.extras(el, site.extras)
        for c in site.children:
            self.generic(el, c, "children")
        return name

    def shape(self, parent: etree._Element, m: Mesh, seg: str, k: int) -> None:
        shape = etree.SubElement(parent, "Shape")
        if m.appearance is not None:
            self.generic(shape, m.appearance.node, "appearance")
        if m.key is not None and m.key in self.mesh_defs:
            etree.SubElement(shape, m.kind, USE=self.mesh_defs[m.key])
            return
        g = etree.SubElement(shape, m.kind)
        shared = m.key is not None and self.mesh_counts.get(m.key, 0) > 1
        if m.name or shared:
            name = self.unique_id(m.name or f"{seg}_geometry_{k}")
            g.set("DEF", name)
            if m.key is not None:
                self.mesh_defs[m.key] = name
        _geometry_attributes(g, m)
        if m.shares_coord and self.segment_coord:
            etree.SubElement(g, "Coordinate", USE=self.segment_coord)
        else:
            etree.SubElement(g, "Coordinate", point=format_floats(m.points, group=3))
        _vertex_data(g, m)

    def routes(self, scene_el: etree._Element, joints: list[Joint]) -> None:
        """The source's ROUTEs, between the nodes written here: those into a joint re-pointed at its
        HAnimJoint; an animated translation of a joint whose place the rebase moved into its
        translation gets its PositionInterpolator's values moved by the same offset."""
        by_def = {j.source_def: j for j in joints if j.source_def}
        written = {el.get("DEF"): el for el in scene_el.iter() if el.get("DEF")}
        offsets: dict[str, np.ndarray] = {}
        dropped = []
        for r in self.h.routes:
            ends = []
            for node, fieldname in ((r.from_node, r.from_field), (r.to_node, r.to_field)):
                j = by_def.get(node)
                ends.append(joint_def(j.name) if j is not None else self.source_defs.get(node))
            if None in ends:
                dropped.append(r)
                continue
            j = by_def.get(r.to_node)
            if j is not None and r.to_field in ("translation", "set_translation") and np.any(j.translation_offset):
                source = written.get(ends[0])
                moved = offsets.get(ends[0])
                if source is None or (moved is not None and not np.array_equal(moved, j.translation_offset)) or (
                        moved is None and not _shift_translations(source, j.translation_offset)):
                    dropped.append(r)
                    continue
                offsets[ends[0]] = j.translation_offset
            etree.SubElement(scene_el, "ROUTE", fromNode=ends[0], fromField=r.from_field, toNode=ends[1],
                             toField=r.to_field)
        if dropped:
            r = dropped[0]
            log.warning("%s:%d: %d ROUTE(s) not carried over, their nodes not written (the first: %s.%s TO %s.%s)",
                        self.h.source, r.line, len(dropped), r.from_node, r.from_field, r.to_node, r.to_field)

    def script(self, scene: etree._Element, joints: list[Joint]) -> None:
        names = [j.name for j in joints]
        el = etree.SubElement(scene, "Script", DEF=SCRIPT_NAME)
        # Mixed content is not re-indented by lxml, so the line breaks are set here.
        indent = "\n      "
        first = etree.SubElement(el, "field", accessType="inputOnly", name="set_pose", type="MFRotation",
                         appinfo="one rotation per joint, in the order of the humanoid's joints list: "
                         + " ".join(names))
        first.tail = indent
        for n in names:
            f = etree.SubElement(el, "field", accessType="outputOnly", name=rotation_field(n), type="SFRotation")
            f.tail = indent
        f.tail = "\n    "
        lines = ["", "ecmascript:", "function set_pose (value, timestamp)", "{",
                 "    var n = value.length;"]
        for i, n in enumerate(names):
            lines.append(f"    if (n > {i}) {rotation_field(n)} = value[{i}];")
        lines += ["}", ""]
        el.text = etree.CDATA("\n".join(lines))
        # The CDATA must come first (lxml can only put it in .text); the newline after it
        # is carried by the first field's indentation.
        for n in names:
            etree.SubElement(scene, "ROUTE", fromNode=SCRIPT_NAME, fromField=rotation_field(n),
                             toNode=joint_def(n), toField="set_rotation")


def _floats_of(el: etree._Element, attr: str, default: str) -> np.ndarray:
    return np.array(el.get(attr, default).replace(",", " ").split(), dtype=float)


def _shift_translations(el: etree._Element, offset: np.ndarray) -> bool:
    """Make the translations a node sends all ``offset`` larger (a PositionInterpolator's values; a
    PlaneSensor's offset and, on the axes it clamps, its limits); False for any other node."""
    if el.tag == "PositionInterpolator":
        values = _floats_of(el, "keyValue", "").reshape(-1, 3)
        el.set("keyValue", format_floats(values + offset, group=3))
        return True
    if el.tag == "PlaneSensor":
        el.set("offset", format_floats(_floats_of(el, "offset", "0 0 0") + offset))
        lo, hi = _floats_of(el, "minPosition", "0 0"), _floats_of(el, "maxPosition", "-1 -1")
        clamped = lo <= hi
        if clamped.any():
            el.set("minPosition", format_floats(np.where(clamped, lo + offset[:2], lo)))
            el.set("maxPosition", format_floats(np.where(clamped, hi + offset[:2], hi)))
        return True
    return False


def to_x3d(h: Humanoid, options: X3DOptions | None = None) -> bytes:
    """The humanoid as an X3D XML document (UTF-8 bytes)."""
    return _Writer(h, options or X3DOptions()).document()
