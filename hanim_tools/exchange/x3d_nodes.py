"""Scene nodes as X3D XML: any node of the scene graph, with its sharing, PROTOs and ROUTEs.

:class:`NodeWriter` writes what the readers give (:class:`~hanim_tools.scene.Node`)
as X3D XML elements (ISO/IEC 19776-1): DEF/USE sharing kept, VRML97 field
names that X3D renamed written by their X3D names, H-Anim 1.1 PROTO instances
as their HAnim nodes, Scripts with their interface and code, other PROTOs as
``ProtoDeclare``/``ExternProtoDeclare`` with ``ProtoInstance``\\ s (``IS``
links as ``<IS><connect/></IS>``). The humanoid writer (:mod:`.x3d`) builds on
it and writes the humanoid in place of its source node (:meth:`NodeWriter.hook`).
"""

from __future__ import annotations

import contextlib
import re
from typing import Any, Iterator

import numpy as np
from lxml import etree

from hanim_tools import scene
from hanim_tools.exchange.numfmt import format_float, format_floats, format_ints
from hanim_tools.scene import HANIM_PROTOS

__all__ = ["NodeWriter", "HANIM_PROTOS", "x3d_type", "mfstring", "value_attr", "typed_attr"]

# VRML97 interface access types and their X3D names.
ACCESS = {"field": "initializeOnly", "exposedField": "inputOutput", "eventIn": "inputOnly", "eventOut": "outputOnly"}
# VRML97 fields that X3D renamed (ISO/IEC 19775-1 keeps the nodes, renames the fields).
X3D_FIELDS = {("LOD", "level"): "children", ("Switch", "choice"): "children", ("Collision", "collide"): "enabled"}
NCNAME_BAD = re.compile(r"[^A-Za-z0-9_.\-]")
_CODE = re.compile(r"^\s*(java|ecma|vrml)script:")


def x3d_type(node: scene.Node) -> str:
    """The X3D node type to write: H-Anim 1.1 PROTO instances become their HAnim nodes."""
    if node.proto is not None and node.type in HANIM_PROTOS:
        return "HAnim" + node.type
    return node.type


def is_instance(node: scene.Node) -> bool:
    """A node to be written as a ProtoInstance (an instance of a PROTO other than H-Anim's)."""
    return node.proto is not None and node.type not in HANIM_PROTOS


def mfstring(values: list[str]) -> str:
    return " ".join('"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"' for v in values)


def _nodes_of(value: Any) -> list[scene.Node] | None:
    """The nodes an SFNode/MFNode value holds, or None for other values."""
    if isinstance(value, scene.Node):
        return [value]
    if isinstance(value, list) and value and all(isinstance(v, scene.Node) for v in value):
        return value
    return None


def value_attr(value: Any) -> str | None:
    """An attribute string for a field value whose type the value itself says (None for nodes)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        return format_float(value)
    if isinstance(value, str):
        return value
    if isinstance(value, tuple):
        return format_floats(value)
    if isinstance(value, np.ndarray):
        if value.dtype.kind in "iu":
            return format_ints(value)
        return format_floats(value, group=value.shape[1] if value.ndim == 2 and value.shape[1] > 1 else 1)
    if isinstance(value, list):
        if not value:
            return None
        if all(isinstance(v, str) for v in value):
            return mfstring(value)
        if all(isinstance(v, bool) for v in value):
            return " ".join("true" if v else "false" for v in value)
        if all(isinstance(v, (int, np.integer)) for v in value):
            return " ".join(str(int(v)) for v in value)
        if all(isinstance(v, (int, float, np.integer, np.floating)) for v in value):
            return format_floats(value)
    return None


def typed_attr(ftype: str, value: Any) -> str | None:
    """An attribute string for a value of a declared X3D field type (SFString unquoted, MFString quoted)."""
    if value is None or isinstance(value, scene.IsLink):
        return None
    if ftype == "SFString":
        return value if isinstance(value, str) else value_attr(value)
    if ftype == "MFString":
        return mfstring([value] if isinstance(value, str) else [str(v) for v in value])
    if ftype == "SFBool" and isinstance(value, str):
        return value.lower()
    return value_attr(value)


class NodeWriter:
    """Writes scene nodes as X3D XML, each DEF once and every later reference as a USE."""

    def __init__(self) -> None:
        self.used_ids: set[str] = set()
        self.node_defs: dict[int, str] = {}  # id(scene node) -> its DEF here
        self.source_defs: dict[str, str] = {}  # a scene node's DEF name in the source -> its DEF here

    def unique_id(self, wanted: str) -> str:
        base = NCNAME_BAD.sub("_", wanted) or "node"
        if not (base[0].isalpha() or base[0] == "_"):
            base = "_" + base
        name, k = base, 2
        while name in self.used_ids:
            name = f"{base}_{k}"
            k += 1
        self.used_ids.add(name)
        return name

    @contextlib.contextmanager
    def scope(self) -> Iterator[None]:
        """A name scope of its own (a PROTO body's DEF names are its own)."""
        saved = self.used_ids, self.node_defs, self.source_defs
        self.used_ids, self.node_defs, self.source_defs = set(), {}, {}
        try:
            yield
        finally:
            self.used_ids, self.node_defs, self.source_defs = saved

    def hook(self, parent: etree._Element, node: scene.Node, container: str | None) -> bool:
        """Write ``node`` some other way and return True, or return False (the generic writing)."""
        return False

    @staticmethod
    def _container(el: etree._Element, tag: str, container: str | None) -> None:
        if container is not None and scene.DEFAULT_CONTAINER.get(tag, "children") != container:
            el.set("containerField", container)

    def generic(self, parent: etree._Element, node: scene.Node, container: str | None) -> None:
        """Write a scene node and its subtree (``container`` None: inside a field or fieldValue)."""
        if self.hook(parent, node, container):
            return
        tag = "ProtoInstance" if is_instance(node) else x3d_type(node)
        if id(node) in self.node_defs:
            el = etree.SubElement(parent, tag, USE=self.node_defs[id(node)])
            if tag == "ProtoInstance":
                el.set("name", node.type)
            self._container(el, tag, container)
            return
        el = etree.SubElement(parent, tag)
        if node.def_name:
            name = self.unique_id(node.def_name)
            el.set("DEF", name)
            self.node_defs[id(node)] = name
            self.source_defs.setdefault(node.def_name, name)
        if tag == "ProtoInstance":
            self.proto_instance(el, node, container)
            return
        if tag == "Script":
            self.script_node(el, node, container)
            return
        self.is_connects(el, [(k, v.name) for k, v in node.fields.items() if isinstance(v, scene.IsLink)])
        for key, value in node.fields.items():
            if not isinstance(value, scene.IsLink) and value is not None:
                self.write_field(el, X3D_FIELDS.get((node.type, key), key), value)
        self._container(el, tag, container)

    def write_field(self, el: etree._Element, key: str, value: Any) -> None:
        """One field of a node: its nodes as child elements, anything else as an attribute by its type."""
        nodes = _nodes_of(value)
        if nodes is not None:
            for n in nodes:
                self.generic(el, n, key)
            return
        ftype = scene.field_type(el.tag, key)
        text = typed_attr(ftype, value) if ftype else value_attr(value)
        if text is not None:
            el.set(key, text)

    def is_connects(self, el: etree._Element, links: list[tuple[str, str]]) -> None:
        """``<IS>`` with one ``<connect>`` per (node field, PROTO field) of a node in a PROTO body."""
        if links:
            is_el = etree.SubElement(el, "IS")
            for node_field, proto_field in links:
                etree.SubElement(is_el, "connect", nodeField=node_field, protoField=proto_field)

    def field_decl(self, parent: etree._Element, d: scene.FieldDecl, with_value: bool = True) -> etree._Element:
        """One interface declaration as an X3D ``<field>``, with its value (child nodes for node types)."""
        f = etree.SubElement(parent, "field", accessType=ACCESS.get(d.access, d.access), type=d.type, name=d.name)
        if with_value:
            self.field_value(f, d.type, d.default)
        return f

    def field_value(self, el: etree._Element, ftype: str, value: Any) -> None:
        nodes = _nodes_of(value)
        if nodes is not None:
            for v in nodes:
                self.generic(el, v, None)
            return
        text = typed_attr(ftype, value)
        if text is not None:
            el.set("value", text)

    def script_node(self, el: etree._Element, node: scene.Node, container: str | None) -> None:
        """A Script of the source: its interface as X3D <field>s, inline code as ecmascript: in CDATA."""
        links = [(k, v.name) for k, v in node.fields.items() if isinstance(v, scene.IsLink)]
        links += [(d.name, d.is_link) for d in node.interface if d.is_link]
        for d in node.interface:  # the schema's order: the fields, then IS (X3DScriptNode's sequence)
            self.field_decl(el, d, with_value=not d.is_link)
        self.is_connects(el, links)
        for key, value in node.fields.items():
            if key == "url" or isinstance(value, (scene.Node, scene.IsLink)) or value is None:
                continue
            text = value_attr(value)
            if text is not None:
                el.set(key, text)
        urls = node.fields.get("url")
        urls = [u for u in (urls if isinstance(urls, list) else []) if isinstance(u, str)]
        code = [u for u in urls if _CODE.match(u)]
        if code:
            el.text = etree.CDATA("\n" + _CODE.sub("ecmascript:", code[0]) + "\n")
        elif urls:
            el.set("url", mfstring(urls))
        self._container(el, "Script", container)

    def proto_instance(self, el: etree._Element, node: scene.Node, container: str | None) -> None:
        """An instance of a PROTO or EXTERNPROTO: its name and a fieldValue per field set."""
        el.set("name", node.type)
        self._container(el, "ProtoInstance", container)
        proto = node.proto
        assert proto is not None
        self.is_connects(el, [(k, v.name) for k, v in node.fields.items() if isinstance(v, scene.IsLink)])
        for key, value in node.fields.items():
            if isinstance(value, scene.IsLink) or value is None:
                continue
            d = proto.decl(key)
            fv = etree.SubElement(el, "fieldValue", name=key)
            self.field_value(fv, d.type if d is not None else "", value)

    def proto_declarations(self, parent: etree._Element, protos: list[scene.Proto]) -> None:
        """ProtoDeclare (interface, body and its ROUTEs) or ExternProtoDeclare for each PROTO."""
        for p in protos:
            if p.external:
                el = etree.SubElement(parent, "ExternProtoDeclare", name=p.name)
                if p.urls:
                    el.set("url", mfstring(p.urls))
                for d in p.interface:
                    self.field_decl(el, d, with_value=False)
                continue
            el = etree.SubElement(parent, "ProtoDeclare", name=p.name)
            interface = etree.SubElement(el, "ProtoInterface")
            for d in p.interface:
                self.field_decl(interface, d, with_value=d.access in ("field", "exposedField", "initializeOnly",
                                                                      "inputOutput"))
            body = etree.SubElement(el, "ProtoBody")
            with self.scope():
                for n in p.body:
                    self.generic(body, n, "children")
                for r in p.routes:
                    ends = self.source_defs.get(r.from_node), self.source_defs.get(r.to_node)
                    if None not in ends:
                        etree.SubElement(body, "ROUTE", fromNode=ends[0], fromField=r.from_field,
                                         toNode=ends[1], toField=r.to_field)
