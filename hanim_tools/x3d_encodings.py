"""The other two X3D encodings: ClassicVRML (ISO/IEC 19776-2, ``.x3dv``) and JSON (ISO/IEC 19776-5, ``.x3dj``).

Both are written from the X3D XML document the writer (:mod:`.x3d`) makes, so
one writer decides what a scene holds and the encodings only spell it:
:func:`xml_to_classic` and :func:`xml_to_json`. :func:`json_to_xml` turns a
JSON document back into XML for the XML reader; the ClassicVRML encoding is
read by the VRML parser, which takes X3D's statements and access names.

Field values are spelled by their types: the X3D 4.0 node table
(:data:`~hanim_tools.scene.X3D_NODES`), the declared types of Script fields
and PROTO interfaces, and, for a field neither names, by its text.
"""

from __future__ import annotations

import json
import re
from typing import Any

from lxml import etree

from . import scene
from .errors import X3DInputError
from .scene import default_container

__all__ = ["xml_to_classic", "xml_to_json", "json_to_xml"]

_SPECIAL = {"ROUTE", "IS", "connect", "field", "fieldValue", "ProtoInterface", "ProtoBody", "meta", "head",
            "component", "unit", "Scene", "X3D", "IMPORT", "EXPORT"}
_SKIP = {"DEF", "USE", "containerField"}
_NUMBER = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$")
_ACCESS_CLASSIC = {"initializeOnly": "initializeOnly", "inputOutput": "inputOutput", "inputOnly": "inputOnly",
                   "outputOnly": "outputOnly", "field": "initializeOnly", "exposedField": "inputOutput",
                   "eventIn": "inputOnly", "eventOut": "outputOnly"}


def _strings(text: str) -> list[str]:
    from .x3d_reader import parse_attribute

    return parse_attribute(text, "MFString", "MFString")


def _quote(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _guess_type(text: str) -> str:
    """A field type for a value no table names, from its text."""
    words = text.replace(",", " ").split()
    if words and all(w in ("true", "false", "TRUE", "FALSE") for w in words):
        return "SFBool" if len(words) == 1 else "MFBool"
    if text.lstrip().startswith('"'):
        return "MFString"
    if words and all(_NUMBER.match(w) for w in words):
        return "SFFloat" if len(words) == 1 else ("MFFloat" if "," in text or len(words) > 4 else "SFVec3f")
    return "SFString"


class _Types:
    """Field types of elements: the node table, and the interfaces of the PROTOs declared so far."""

    def __init__(self) -> None:
        self.protos: dict[str, dict[str, str]] = {}

    def declare(self, el: etree._Element) -> None:
        holder = el.find("ProtoInterface") if el.tag == "ProtoDeclare" else el
        fields = holder.findall("field") if holder is not None else []
        self.protos[el.get("name", "")] = {f.get("name", ""): f.get("type", "") for f in fields}

    def of(self, el: etree._Element, attr: str) -> str | None:
        if el.tag == "ProtoInstance":
            return self.protos.get(el.get("name", ""), {}).get(attr)
        return scene.field_type(el.tag, attr)

    def children_by_field(self, el: etree._Element) -> list[tuple[str, list[etree._Element]]]:
        """The element's child nodes grouped by the field they go to, in order of first appearance."""
        groups: dict[str, list[etree._Element]] = {}
        for c in el:
            if not isinstance(c.tag, str) or c.tag in _SPECIAL or c.tag in ("ProtoDeclare", "ExternProtoDeclare"):
                continue
            cf = c.get("containerField") or default_container(c.tag, el.tag, c.get("USE") is not None)
            groups.setdefault(cf, []).append(c)
        return list(groups.items())

    def single(self, el: etree._Element, field: str) -> bool:
        t = self.of(el, field)
        return t == "SFNode" if t is not None else scene.single_node_field(el.tag, field)


# -- ClassicVRML -------------------------------------------------------------


def _classic_value(ftype: str | None, text: str) -> str:
    t = ftype or _guess_type(text)
    if t == "SFString":
        return _quote(text)
    if t == "MFString":
        return "[ " + " ".join(_quote(s) for s in _strings(text)) + " ]"
    if t in ("SFBool", "MFBool"):
        words = ["TRUE" if w.lower() == "true" else "FALSE" for w in text.replace(",", " ").split()]
        return words[0] if t == "SFBool" and words else "[ " + " ".join(words) + " ]"
    if t.startswith("MF"):
        return "[ " + text.strip() + " ]"
    return text.strip()


class _Classic:
    def __init__(self) -> None:
        self.types = _Types()
        self.lines: list[str] = []

    def emit(self, depth: int, text: str) -> None:
        self.lines.append("  " * depth + text)

    def statement(self, el: etree._Element, depth: int) -> None:
        tag = el.tag
        if not isinstance(tag, str):
            return
        if tag == "ROUTE":
            self.emit(depth, f"ROUTE {el.get('fromNode')}.{el.get('fromField')} TO {el.get('toNode')}."
                             f"{el.get('toField')}")
        elif tag == "ProtoDeclare":
            self.proto(el, depth)
        elif tag == "ExternProtoDeclare":
            self.types.declare(el)
            self.emit(depth, f"EXTERNPROTO {el.get('name')} [")
            for f in el.findall("field"):
                self.emit(depth + 1, f"{_ACCESS_CLASSIC.get(f.get('accessType', ''), 'inputOutput')} "
                                     f"{f.get('type')} {f.get('name')}")
            self.emit(depth, "] " + _classic_value("MFString", el.get("url", "")))
        elif tag not in _SPECIAL:
            self.node(el, depth, prefix="")

    def proto(self, el: etree._Element, depth: int) -> None:
        self.types.declare(el)
        self.emit(depth, f"PROTO {el.get('name')} [")
        interface = el.find("ProtoInterface")
        for f in (interface.findall("field") if interface is not None else []):
            self.field_decl(f, depth + 1, None)
        self.emit(depth, "]")
        self.emit(depth, "{")
        body = el.find("ProtoBody")
        for c in (body if body is not None else []):
            self.statement(c, depth + 1)
        self.emit(depth, "}")

    def field_decl(self, f: etree._Element, depth: int, links: dict[str, str] | None) -> None:
        head = f"{_ACCESS_CLASSIC.get(f.get('accessType', ''), 'initializeOnly')} {f.get('type')} {f.get('name')}"
        if links and f.get("name") in links:
            self.emit(depth, f"{head} IS {links[f.get('name')]}")
            return
        self.value_of(f, f.get("type", ""), head, depth, f.get("value"))

    def value_of(self, holder: etree._Element, ftype: str, head: str, depth: int, value: str | None) -> None:
        """``head`` and the value a <field> or <fieldValue> holds: child nodes, or its value attribute."""
        nodes = [c for c in holder if isinstance(c.tag, str) and c.tag not in _SPECIAL]
        if ftype in ("SFNode", "MFNode") or nodes:
            if ftype == "SFNode" or (not ftype and len(nodes) == 1):
                if nodes:
                    self.node(nodes[0], depth, prefix=head + " ")
                else:
                    self.emit(depth, head + " NULL")
            else:
                self.emit(depth, head + " [")
                for n in nodes:
                    self.node(n, depth + 1, prefix="")
                self.emit(depth, "]")
        elif value is not None:
            self.emit(depth, f"{head} {_classic_value(ftype or None, value)}")
        elif holder.tag == "field":
            self.emit(depth, head)

    def node(self, el: etree._Element, depth: int, prefix: str) -> None:
        tag = el.get("name") if el.tag == "ProtoInstance" else el.tag
        if el.get("USE"):
            self.emit(depth, f"{prefix}USE {el.get('USE')}")
            return
        d = f"DEF {el.get('DEF')} " if el.get("DEF") else ""
        self.emit(depth, f"{prefix}{d}{tag} {{")
        links = {c.get("nodeField"): c.get("protoField") for c in el.findall("IS/connect")}
        if el.tag == "Script":
            for f in el.findall("field"):
                self.field_decl(f, depth + 1, links)
            links = {k: v for k, v in links.items() if k not in {f.get("name") for f in el.findall("field")}}
            code = (el.text or "").strip()
            if code:
                self.emit(depth + 1, "url [ " + _quote(code) + " ]")
        for attr, value in el.attrib.items():
            if attr in _SKIP or attr.startswith("{") or (el.tag == "ProtoInstance" and attr == "name"):
                continue
            self.emit(depth + 1, f"{attr} {_classic_value(self.types.of(el, attr), value)}")
        for node_field, proto_field in links.items():
            self.emit(depth + 1, f"{node_field} IS {proto_field}")
        if el.tag == "ProtoInstance":
            types = self.types.protos.get(el.get("name", ""), {})
            for fv in el.findall("fieldValue"):
                name = fv.get("name", "")
                self.value_of(fv, types.get(name, ""), name, depth + 1, fv.get("value"))
        for field, kids in self.types.children_by_field(el):
            if self.types.single(el, field) and len(kids) == 1:
                self.node(kids[0], depth + 1, prefix=field + " ")
            else:
                self.emit(depth + 1, field + " [")
                for k in kids:
                    self.node(k, depth + 2, prefix="")
                self.emit(depth + 1, "]")
        self.emit(depth, "}")


def _document(data: bytes) -> etree._Element:
    parser = etree.XMLParser(resolve_entities=False, no_network=True, huge_tree=True, remove_comments=True)
    return etree.fromstring(data, parser)


def xml_to_classic(data: bytes) -> bytes:
    """An X3D XML document in the ClassicVRML encoding (UTF-8 bytes)."""
    root = _document(data)
    w = _Classic()
    w.lines.append(f"#X3D V{root.get('version', '4.0')} utf8")
    w.lines.append(f"PROFILE {root.get('profile', 'Immersive')}")
    head = root.find("head")
    for c in (head if head is not None else []):
        if c.tag == "component":
            w.lines.append(f"COMPONENT {c.get('name')}:{c.get('level', '1')}")
        elif c.tag == "meta":
            w.lines.append(f"META {_quote(c.get('name', ''))} {_quote(c.get('content', ''))}")
    w.lines.append("")
    for el in root.find("Scene"):
        w.statement(el, 0)
    return ("\n".join(w.lines) + "\n").encode("utf-8")


# -- JSON ----------------------------------------------------------------------


def _number(word: str) -> int | float:
    return int(word) if re.fullmatch(r"[+-]?\d+", word) else float(word)


def _json_value(ftype: str | None, text: str) -> Any:
    t = ftype or _guess_type(text)
    if t == "SFString":
        return text
    if t == "MFString":
        return _strings(text)
    words = text.replace(",", " ").split()
    if t in ("SFBool", "MFBool"):
        vals = [w.lower() == "true" for w in words]
        return vals[0] if t == "SFBool" and vals else vals
    try:
        nums = [_number(w) for w in words]
    except ValueError:
        return text
    if t.startswith("SF") and len(nums) == 1 and t != "SFImage":
        return nums[0]
    return nums


class _Json:
    def __init__(self) -> None:
        self.types = _Types()

    def statement(self, el: etree._Element) -> dict | None:
        if not isinstance(el.tag, str):
            return None
        if el.tag == "ROUTE":
            return {"ROUTE": {"@" + k: v for k, v in el.attrib.items()}}
        if el.tag == "ProtoDeclare":
            self.types.declare(el)
            interface = el.find("ProtoInterface")
            body = el.find("ProtoBody")
            out: dict[str, Any] = {"@name": el.get("name")}
            out["ProtoInterface"] = {"field": [self.field(f) for f in
                                               (interface.findall("field") if interface is not None else [])]}
            out["ProtoBody"] = {"-children": [s for s in (self.statement(c) for c in
                                                           (body if body is not None else [])) if s]}
            return {"ProtoDeclare": out}
        if el.tag == "ExternProtoDeclare":
            self.types.declare(el)
            return {"ExternProtoDeclare": {"@name": el.get("name"), "@url": _strings(el.get("url", "")),
                                           "field": [self.field(f) for f in el.findall("field")]}}
        if el.tag in _SPECIAL:
            return None
        return self.node(el)

    def field(self, f: etree._Element, ftype: str | None = None) -> dict:
        out: dict[str, Any] = {"@" + k: v for k, v in f.attrib.items() if k != "value"}
        ftype = f.get("type") if ftype is None else ftype
        nodes = [c for c in f if isinstance(c.tag, str) and c.tag not in _SPECIAL]
        if nodes:
            out["-children"] = [self.node(n) for n in nodes]
        elif f.get("value") is not None:
            out["@value"] = _json_value(ftype or None, f.get("value"))
        return out

    def node(self, el: etree._Element) -> dict:
        out: dict[str, Any] = {}
        for attr, value in el.attrib.items():
            if attr == "containerField" or attr.startswith("{"):
                continue
            if attr in ("DEF", "USE") or (el.tag == "ProtoInstance" and attr == "name"):
                out["@" + attr] = value
            else:
                out["@" + attr] = _json_value(self.types.of(el, attr), value)
        connects = el.findall("IS/connect")
        if connects:
            out["IS"] = {"connect": [{"@nodeField": c.get("nodeField"), "@protoField": c.get("protoField")}
                                     for c in connects]}
        if el.tag == "Script":
            fields = el.findall("field")
            if fields:
                out["field"] = [self.field(f) for f in fields]
            if (el.text or "").strip():
                out["#sourceCode"] = el.text.strip("\n").split("\n")
        if el.tag == "ProtoInstance":
            types = self.types.protos.get(el.get("name", ""), {})
            values = [self.field(fv, types.get(fv.get("name", ""), "")) for fv in el.findall("fieldValue")]
            if values:
                out["fieldValue"] = values
        for field, kids in self.types.children_by_field(el):
            nodes = [self.node(k) for k in kids]
            out["-" + field] = nodes[0] if self.types.single(el, field) and len(nodes) == 1 else nodes
        return {el.tag: out}


def xml_to_json(data: bytes) -> bytes:
    """An X3D XML document in the JSON encoding (UTF-8 bytes)."""
    root = _document(data)
    v = root.get("version", "4.0")
    x3d: dict[str, Any] = {"encoding": "UTF-8", "@profile": root.get("profile", "Immersive"), "@version": v,
                           "@xsd:noNamespaceSchemaLocation": f"https://www.web3d.org/specifications/x3d-{v}.xsd",
                           "JSON schema": f"https://www.web3d.org/specifications/x3d-{v}-JSONSchema.json"}
    head = root.find("head")
    if head is not None:
        h: dict[str, list] = {}
        for c in head:
            if c.tag in ("component", "meta", "unit"):
                h.setdefault(c.tag, []).append({"@" + k: (int(val) if k == "level" else val)
                                               for k, val in c.attrib.items()})
        x3d["head"] = h
    w = _Json()
    x3d["Scene"] = {"-children": [s for s in (w.statement(el) for el in root.find("Scene")) if s]}
    return (json.dumps({"X3D": x3d}, indent=1, ensure_ascii=False) + "\n").encode("utf-8")


# -- JSON back to XML -----------------------------------------------------------


def _attr_text(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, list):
        if all(isinstance(v, str) for v in value):
            return " ".join(_quote(v) for v in value)
        return " ".join(_attr_text(v) for v in value)
    if isinstance(value, float) and value.is_integer() and abs(value) < 1e15:
        return str(int(value))
    return str(value)


def _json_element(parent: etree._Element, tag: str, body: Any, container: str | None, where: str) -> None:
    if not isinstance(body, dict):
        raise X3DInputError(f"{where}: {tag} must be a JSON object")
    el = etree.SubElement(parent, tag)
    for key, value in body.items():
        if key.startswith("@"):
            name = key[1:]
            el.set(name, value if isinstance(value, str) and name in ("DEF", "USE", "name") else _attr_text(value))
    if container is not None and container != default_container(tag, parent.tag, el.get("USE") is not None):
        el.set("containerField", container)
    for key, value in body.items():
        if key == "#sourceCode":
            el.text = etree.CDATA("\n" + "\n".join(value if isinstance(value, list) else [str(value)]) + "\n")
        elif key == "IS":
            is_el = etree.SubElement(el, "IS")
            for c in value.get("connect", []):
                etree.SubElement(is_el, "connect", nodeField=str(c.get("@nodeField", "")),
                                 protoField=str(c.get("@protoField", "")))
        elif key in ("field", "fieldValue", "connect"):
            for f in value:
                _json_element(el, key, f, None, where)
        elif key in ("ProtoInterface", "ProtoBody"):
            _json_element(el, key, value, None, where)
        elif key.startswith("-"):
            field = key[1:]
            for child in (value if isinstance(value, list) else [value]):
                if not isinstance(child, dict) or len(child) != 1:
                    raise X3DInputError(f"{where}: each node of {tag}.{field} must be an object with one key")
                (ctag, cbody), = child.items()
                if ctag.startswith("#"):
                    continue  # comments
                _json_element(el, ctag, cbody, None if tag in ("field", "fieldValue", "ProtoBody", "Scene")
                              else field, where)


def json_to_xml(text: str, filename: str = "<x3dj>") -> bytes:
    """An X3D JSON document as X3D XML bytes, for the XML reader."""
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise X3DInputError(f"{filename}:{exc.lineno}:{exc.colno}: not valid JSON: {exc.msg}") from None
    x3d = doc.get("X3D") if isinstance(doc, dict) else None
    if not isinstance(x3d, dict):
        raise X3DInputError(f"{filename}: expected an X3D JSON document (an object with the key \"X3D\")")
    root = etree.Element("X3D", profile=str(x3d.get("@profile", "Immersive")), version=str(x3d.get("@version", "")))
    head = etree.SubElement(root, "head")
    for tag, items in (x3d.get("head") or {}).items():
        for item in items if isinstance(items, list) else [items]:
            etree.SubElement(head, tag, {k[1:]: _attr_text(v) for k, v in item.items() if k.startswith("@")})
    scene_el = etree.SubElement(root, "Scene")
    for child in (x3d.get("Scene") or {}).get("-children", []):
        if not isinstance(child, dict) or len(child) != 1:
            raise X3DInputError(f"{filename}: each node of the Scene must be an object with one key")
        (tag, body), = child.items()
        if not tag.startswith("#"):
            _json_element(scene_el, tag, body, None, filename)
    return etree.tostring(root, encoding="UTF-8")
