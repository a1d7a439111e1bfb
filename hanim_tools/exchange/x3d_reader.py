"""X3D XML reader for H-Anim humanoids (X3D 3.0 to 4.0, ISO/IEC 19776-1).

:func:`read_x3d` parses the XML with lxml into the same generic scene graph
the VRML97 parser builds (:class:`~hanim_tools.scene.Node`: DEF/USE give the
same object, attribute values typed by the node's field table), resolving
each child's field from its ``containerField`` or the X3D default, and hands
it to :func:`~hanim_tools.humanoid.extract.from_scene`. The model keeps the humanoid
as authored, so X3D written by hanim-rebase reads back and writes again byte
for byte.

Recognised and regenerated on writing: the ``MotionUpdater`` Script and its
ROUTEs, and the ``set_pose`` order line of the humanoid's info. Not carried
over, with a warning naming the node and line: IMPORT and EXPORT.
"""

from __future__ import annotations

import logging
import re

import numpy as np
from lxml import etree

from hanim_tools import scene
from hanim_tools.errors import X3DInputError
from hanim_tools.exchange.vrml_reader import MAX_DEPTH
from hanim_tools.humanoid import extract
from hanim_tools.humanoid.model import SCRIPT_NAME, Humanoid

__all__ = ["read_x3d", "parse_x3d", "parse_attribute", "humanoid_of_x3d"]

log = logging.getLogger(__name__)

_WIDTH = {"Float": 1, "Time": 1, "Double": 1, "Int32": 1, "Vec2f": 2, "Vec2d": 2, "Vec3f": 3, "Vec3d": 3,
          "Color": 3, "Rotation": 4, "ColorRGBA": 4, "Vec4f": 4, "Vec4d": 4}
_MFSTRING = re.compile(r'"([^"\\]*(?:\\.[^"\\]*)*)"', re.S)
_UNESCAPE = re.compile(r"\\(.)", re.S)
_SKIP_ATTRS = {"DEF", "USE", "containerField", "class", "id", "style"}
_UNSUPPORTED = {"IMPORT", "EXPORT"}
_POSE_ORDER = f"{SCRIPT_NAME}.set_pose order: "


def parse_attribute(value: str, ftype: str, where: str):
    """An X3D XML attribute string as a typed value (the same types the VRML parser gives)."""
    kind = ftype[2:]
    mf = ftype.startswith("MF")
    if kind == "String":
        if not mf:
            return value
        found = _MFSTRING.findall(value)
        if not found and value.strip():
            return [value.strip()]  # browsers accept one unquoted string
        return [_UNESCAPE.sub(r"\1", s) for s in found]
    if kind == "Bool":
        words = value.replace(",", " ").split()
        if any(w not in ("true", "false", "TRUE", "FALSE") for w in words) or (not mf and len(words) != 1):
            raise X3DInputError(f"{where} expects {'booleans' if mf else 'true or false'}, got {value!r}")
        vals = [w.lower() == "true" for w in words]
        return vals if mf else vals[0]
    if kind == "Node":
        raise X3DInputError(f"{where} is a node field and cannot be an attribute")
    integer = kind == "Int32" or kind == "Image"
    text = value.replace(",", " ")
    try:
        arr = np.array(text.split(), dtype=np.int64 if integer else np.float64)
    except (ValueError, OverflowError):
        raise X3DInputError(f"{where} expects {'integers' if integer else 'numbers'}, got {value[:60]!r}") from None
    if not integer and not np.isfinite(arr).all():
        raise X3DInputError(f"{where} holds a number that is not finite")
    if kind == "Int32" and arr.size and (arr.min() < -(2**31) or arr.max() > 2**31 - 1):
        bad = arr[(arr < -(2**31)) | (arr > 2**31 - 1)][0]
        raise X3DInputError(f"{where}: {bad} is outside the 32-bit integer range")
    if kind == "Image":
        return [int(v) for v in arr]
    width = _WIDTH.get(kind, 1)
    if mf:
        if arr.size % width:
            raise X3DInputError(f"{where} expects a multiple of {width} numbers, got {arr.size}")
        return arr if width == 1 else arr.reshape(-1, width)
    if arr.size != width:
        raise X3DInputError(f"{where} expects {width} number{'s' if width > 1 else ''}, got {arr.size}")
    return (int(arr[0]) if integer else float(arr[0])) if width == 1 else tuple(float(v) for v in arr)


class _Reader:
    def __init__(self, filename: str) -> None:
        self.filename = filename
        self.defs: dict[str, scene.Node] = {}
        self.warnings: list[str] = []
        self.routes: list[scene.Route] = []
        self.open: list[str | None] = []  # DEF names (or None) of the elements being read
        self.protos: dict[str, scene.Proto] = {}

    def warn(self, el, message: str) -> None:
        text = f"{self.filename}:{el.sourceline}: {message}"
        self.warnings.append(text)
        log.warning(text)

    def error(self, el, message: str) -> X3DInputError:
        return X3DInputError(f"{self.filename}:{el.sourceline}: {message}")

    def node(self, el) -> scene.Node | None:
        tag = el.tag
        if not isinstance(tag, str):
            return None  # comments and processing instructions
        if tag == "ROUTE":
            self.routes.append(scene.Route(el.get("fromNode", ""), el.get("fromField", ""), el.get("toNode", ""),
                                          el.get("toField", ""), el.sourceline or 0))
            return None
        if tag == "ProtoDeclare":
            self.proto_declare(el)
            return None
        if tag == "ExternProtoDeclare":
            self.extern_proto(el)
            return None
        if tag in _UNSUPPORTED:
            name = el.get("name") or el.get("DEF") or el.get("url") or ""
            self.warn(el, f"{tag} {name} is not supported and is not carried over".replace("  ", " "))
            return None
        if tag in ("field", "fieldValue", "IS", "connect", "meta", "head", "component", "unit"):
            return None
        use = el.get("USE")
        if use is not None:
            if use not in self.defs:
                raise self.error(el, f"USE of undefined node name {use!r}")
            if use in self.open:
                raise self.error(el, f"USE {use} inside the node it names (a cycle)")
            return self.defs[use]
        if len(self.open) >= MAX_DEPTH:
            raise self.error(el, f"nodes are nested too deeply (more than {MAX_DEPTH})")
        proto = None
        if tag == "ProtoInstance":
            tag = el.get("name", "")
            proto = self.protos.get(tag)
            if proto is None:
                raise self.error(el, f"ProtoInstance of {tag!r}, which no ProtoDeclare or ExternProtoDeclare "
                                     "before it declares")
        node = scene.Node(tag, def_name=el.get("DEF"), line=el.sourceline or 0, proto=proto)
        if node.def_name:
            self.defs[node.def_name] = node
        self.open.append(node.def_name)
        try:
            return self._fill(el, node, tag)
        finally:
            self.open.pop()

    def _fill(self, el, node: scene.Node, tag: str) -> scene.Node:
        if node.proto is not None:
            return self.instance(el, node)
        for attr, value in el.attrib.items():
            if attr in _SKIP_ATTRS or attr.startswith("{"):
                continue
            ftype = scene.field_type(tag, attr)
            where = f"{self.filename}:{el.sourceline}: attribute {attr!r} of {tag}"
            node.fields[attr] = parse_attribute(value, ftype, where) if ftype else value
        if tag == "Script":
            self.script(el, node)
        self.is_links(el, node)
        for child in el:
            cn = self.node(child)
            if cn is None:
                continue
            cf = child.get("containerField") or scene.default_container(child.tag, tag, child.get("USE") is not None)
            ftype = scene.field_type(tag, cf)
            if ftype is not None and ftype not in ("SFNode", "MFNode"):
                raise self.error(child, f"containerField {cf!r} of {child.tag} names a field of {tag} that "
                                        f"holds no node ({ftype})")
            if scene.single_node_field(tag, cf):
                node.fields[cf] = cn
            else:
                node.fields.setdefault(cf, []).append(cn)
        return node

    def value(self, el, ftype: str, what: str):
        """The value of a <field> or <fieldValue>: its child nodes, or its value attribute by type."""
        nodes = [n for n in (self.node(c) for c in el) if n is not None]
        if ftype in ("SFNode", "MFNode"):
            return (nodes[0] if nodes else None) if ftype == "SFNode" else nodes
        value = el.get("value")
        if value is None or not ftype:
            return value
        return parse_attribute(value, ftype, f"{self.filename}:{el.sourceline}: {what}")

    def declarations(self, el, with_values: bool = True) -> list[scene.FieldDecl]:
        out = []
        for f in el.findall("field"):
            ftype, name = f.get("type", ""), f.get("name", "")
            value = self.value(f, ftype, f"field {name!r}") if with_values else None
            out.append(scene.FieldDecl(f.get("accessType", "initializeOnly"), ftype, name, value))
        return out

    def script(self, el, node: scene.Node) -> None:
        node.interface.extend(self.declarations(el))
        if el.text and el.text.strip():
            node.fields.setdefault("url", [el.text.strip()])

    def is_links(self, el, node: scene.Node) -> None:
        """<IS><connect nodeField protoField/></IS> of a node in a ProtoBody."""
        for c in el.findall("IS/connect"):
            field, link = c.get("nodeField", ""), c.get("protoField", "")
            decl = next((d for d in node.interface if d.name == field), None)
            if decl is not None:
                decl.is_link = link
            else:
                node.fields[field] = scene.IsLink(link)

    def proto_declare(self, el) -> None:
        name = el.get("name", "")
        interface = el.find("ProtoInterface")
        proto = scene.Proto(name, self.declarations(interface) if interface is not None else [],
                            line=el.sourceline or 0)
        self.protos[name] = proto  # its body may instantiate it
        saved = self.defs, self.routes
        self.defs, self.routes = {}, []
        try:
            body = el.find("ProtoBody")
            proto.body = [n for n in (self.node(c) for c in (body if body is not None else [])) if n is not None]
            proto.routes = self.routes
        finally:
            self.defs, self.routes = saved

    def extern_proto(self, el) -> None:
        name = el.get("name", "")
        urls = parse_attribute(el.get("url", ""), "MFString", "url")
        self.protos[name] = scene.Proto(name, self.declarations(el, with_values=False), external=True,
                                        urls=urls, line=el.sourceline or 0)
        self.warn(el, f"ExternProtoDeclare {name} is not fetched ({', '.join(urls) or 'no url'}); "
                      "its instances are kept as they are")

    def instance(self, el, node: scene.Node) -> scene.Node:
        """A ProtoInstance: its fieldValues typed by the PROTO's interface."""
        assert node.proto is not None
        self.is_links(el, node)
        for fv in el.findall("fieldValue"):
            name = fv.get("name", "")
            decl = node.proto.decl(name)
            if decl is None and not node.proto.external:
                raise self.error(fv, f"PROTO {node.type} declares no field {name!r}")
            node.fields[name] = self.value(fv, decl.type if decl is not None else "", f"fieldValue {name!r}")
        return node


def read_x3d(text: str, filename: str = "<x3d>") -> Humanoid:
    """The H-Anim humanoid of an X3D XML document, as authored.

    Raises :class:`~hanim_tools.errors.X3DInputError` for XML that is not
    well formed or not X3D, and :class:`~hanim_tools.errors.HumanoidError`
    when it holds no usable humanoid.
    """
    return humanoid_of_x3d(parse_x3d(text, filename))


def parse_x3d(text: str, filename: str = "<x3d>") -> scene.Scene:
    """An X3D XML document as the generic scene graph (nodes, PROTOs, ROUTEs, DEF names, meta)."""
    parser = etree.XMLParser(resolve_entities=False, no_network=True, huge_tree=True, remove_comments=True,
                             load_dtd=False)
    try:
        root = etree.fromstring(text.encode("utf-8"), parser)
    except etree.XMLSyntaxError as exc:
        line, col = exc.position if exc.position else (0, 0)
        raise X3DInputError(f"{filename}:{line}:{col}: not well-formed XML: {exc.msg}") from exc
    if root.tag != "X3D":
        raise X3DInputError(f"{filename}:{root.sourceline}: expected an <X3D> document, found <{root.tag}>")
    version = root.get("version", "")
    if version not in ("3.0", "3.1", "3.2", "3.3", "4.0"):
        log.warning("%s: X3D version %r; reading it as 4.0", filename, version)
    scene_el = root.find("Scene")
    if scene_el is None:
        raise X3DInputError(f"{filename}: the X3D document has no <Scene>")
    reader = _Reader(filename)
    nodes = [n for n in (reader.node(el) for el in scene_el) if n is not None]
    head = root.find("head")
    meta = [(m.get("name", ""), m.get("content", "")) for m in (head.findall("meta") if head is not None else [])]
    return scene.Scene(header=f"X3D {version}", nodes=nodes, protos=reader.protos, routes=reader.routes,
                       defs=reader.defs, filename=filename, warnings=reader.warnings, meta=meta)


def humanoid_of_x3d(graph: scene.Scene) -> Humanoid:
    """The humanoid of an X3D scene (any encoding): hanim-rebase's own MotionUpdater, its ROUTEs and
    the pose order line of the info are left out (the writer makes them anew), the source meta kept."""
    motion = [n for n in graph.nodes if n.type == "Script" and n.def_name == SCRIPT_NAME]
    graph.nodes = [n for n in graph.nodes if n not in motion]
    graph.routes = [r for r in graph.routes if not (motion and r.from_node == SCRIPT_NAME)]
    h = extract.from_scene(graph)
    h.motion_updater = bool(motion)
    h.info = [i for i in h.info if not i.startswith(_POSE_ORDER)]
    for name, content in graph.meta:
        if name == "source" and content:
            h.source = content
    h.warnings = graph.warnings + h.warnings
    return h
