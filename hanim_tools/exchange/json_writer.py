"""X3D XML to the JSON encoding (ISO/IEC 19776-5, ``.x3dj``)."""

from __future__ import annotations

import json
import re
from typing import Any

from lxml import etree

from hanim_tools.exchange.x3d_fields import SPECIAL, FieldTypes, document, guess_type, strings

__all__ = ["xml_to_json"]


def _number(word: str) -> int | float:
    return int(word) if re.fullmatch(r"[+-]?\d+", word) else float(word)


def _json_value(ftype: str | None, text: str) -> Any:
    t = ftype or guess_type(text)
    if t == "SFString":
        return text
    if t == "MFString":
        return strings(text)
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
        self.types = FieldTypes()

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
            return {"ExternProtoDeclare": {"@name": el.get("name"), "@url": strings(el.get("url", "")),
                                           "field": [self.field(f) for f in el.findall("field")]}}
        if el.tag in SPECIAL:
            return None
        return self.node(el)

    def field(self, f: etree._Element, ftype: str | None = None) -> dict:
        out: dict[str, Any] = {"@" + k: v for k, v in f.attrib.items() if k != "value"}
        ftype = f.get("type") if ftype is None else ftype
        nodes = [c for c in f if isinstance(c.tag, str) and c.tag not in SPECIAL]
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
    root = document(data)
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
