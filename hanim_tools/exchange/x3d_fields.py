"""X3D XML documents as the other two encodings read them: the field type of every attribute.

The ClassicVRML and JSON writers (:mod:`.classic_writer`, :mod:`.json_writer`) spell the X3D XML
document :mod:`.x3d_writer` makes, so one writer decides what a scene holds and the encodings only
spell it. Field values are spelled by their types: the X3D 4.0 node table
(:data:`~hanim_tools.scene.X3D_NODES`), the declared types of Script fields and PROTO interfaces,
and, for a field neither names, by its text (:func:`guess_type`).
"""

from __future__ import annotations

import re

from lxml import etree

from hanim_tools import scene
from hanim_tools.exchange.x3d_reader import parse_attribute
from hanim_tools.scene import default_container

__all__ = ["FieldTypes", "SPECIAL", "SKIP", "strings", "quote", "guess_type", "document"]

SPECIAL = {"ROUTE", "IS", "connect", "field", "fieldValue", "ProtoInterface", "ProtoBody", "meta", "head",
            "component", "unit", "Scene", "X3D", "IMPORT", "EXPORT"}
SKIP = {"DEF", "USE", "containerField"}
_NUMBER = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$")
_ACCESS_CLASSIC = {"initializeOnly": "initializeOnly", "inputOutput": "inputOutput", "inputOnly": "inputOnly",
                   "outputOnly": "outputOnly", "field": "initializeOnly", "exposedField": "inputOutput",
                   "eventIn": "inputOnly", "eventOut": "outputOnly"}


def strings(text: str) -> list[str]:
    """The values of an MFString attribute."""
    return parse_attribute(text, "MFString", "MFString")


def quote(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'


def guess_type(text: str) -> str:
    """A field type for a value no table names, from its text."""
    words = text.replace(",", " ").split()
    if words and all(w in ("true", "false", "TRUE", "FALSE") for w in words):
        return "SFBool" if len(words) == 1 else "MFBool"
    if text.lstrip().startswith('"'):
        return "MFString"
    if words and all(_NUMBER.match(w) for w in words):
        return "SFFloat" if len(words) == 1 else ("MFFloat" if "," in text or len(words) > 4 else "SFVec3f")
    return "SFString"


class FieldTypes:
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
            if not isinstance(c.tag, str) or c.tag in SPECIAL or c.tag in ("ProtoDeclare", "ExternProtoDeclare"):
                continue
            cf = c.get("containerField") or default_container(c.tag, el.tag, c.get("USE") is not None)
            groups.setdefault(cf, []).append(c)
        return list(groups.items())

    def single(self, el: etree._Element, field: str) -> bool:
        t = self.of(el, field)
        return t == "SFNode" if t is not None else scene.single_node_field(el.tag, field)


def document(data: bytes) -> etree._Element:
    parser = etree.XMLParser(resolve_entities=False, no_network=True, huge_tree=True, remove_comments=True)
    return etree.fromstring(data, parser)
